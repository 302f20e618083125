"""Output of the gradient-quality diagnostics: :func:`format_quality_table` prints a
:class:`~pg_ext.diagnostics.statistics.GradientQuality`, :func:`plot_gradient_quality` draws it.
"""

from __future__ import annotations

import math

from .estimators import SEARCH_METHODS
from .statistics import GradientQuality

# --------------------------------------------------------------------------- output


def _pm(x: float, ci: float, fmt: str = "{:.3f}") -> str:
    if math.isnan(ci):
        return fmt.format(x)
    return f"{fmt.format(x)} ± {fmt.format(ci)}"


def format_quality_table(quality: GradientQuality) -> str:
    """The rows as a fixed-width text table (95% CIs; bias ± its noise level)."""
    head = (f"{'method':16s} {'steps':>7s}  {'cos(g, true)':>15s}  {'pairwise cos':>15s}  "
            f"{'tr Cov / |g|^2':>19s}  {'|bias| / |g|':>15s}")
    lines = [head, "-" * len(head)]
    last = None
    for r in quality.rows:
        if last is not None and r.method != last:
            lines.append("")
        last = r.method
        rv = _pm(r.rel_var, r.rel_var_ci, "{:.3g}")
        lines.append(f"{r.method:16s} {r.steps:7d}  {_pm(r.cos_true, r.cos_true_ci):>15s}  "
                     f"{_pm(r.cos_pair, r.cos_pair_ci):>15s}  {rv:>19s}  {_pm(r.bias, r.bias_se):>15s}")
    return "\n".join(lines)


def plot_gradient_quality(quality: GradientQuality, path=None, title: str | None = None):
    """Cosine to the true gradient (left) and pairwise cosine (right) against env steps per
    estimate, one line per method, 95% CIs as error bars; saved to ``path`` if given. Returns the figure."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullLocator

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), sharey=True)
    styles = {m: ("--" if m in SEARCH_METHODS else "-") for m in quality.methods()}
    for method in quality.methods():
        rows = [r for r in quality.rows if r.method == method]
        x = [r.steps for r in rows]
        for ax, key in zip(axes, ("cos_true", "cos_pair")):
            y = [getattr(r, key) for r in rows]
            err = [0.0 if math.isnan(getattr(r, key + "_ci")) else getattr(r, key + "_ci") for r in rows]
            ax.errorbar(x, y, yerr=err, marker="o", ms=3.5, lw=1.4, ls=styles[method], capsize=2, label=method)
    t = quality.truth
    truth = "exact" if t.exact else f"{t.method}, {t.n_samples:,} steps, rel. error {t.relative_error:.2f}"
    axes[0].set_title(f"cosine to the true gradient ({truth})", fontsize=10)
    axes[1].set_title("pairwise cosine of independent estimates", fontsize=10)
    ticks = sorted({r.n_samples for r in quality.rows})
    for ax in axes:
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticklabels([f"{v / 1000:g}k" if v >= 1000 else str(v) for v in ticks])
        ax.set_xlabel("env steps per estimate")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("cosine")
    axes[0].set_ylim(-0.15, 1.02)
    axes[1].legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    s = quality.setting
    fig.suptitle(title or f"{s.task_id}: linear-Gaussian policy, sigma = {s.sigma}, horizon {s.horizon}", fontsize=11)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(fig)
    return fig
