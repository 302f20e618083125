"""Shared pieces of the benchmark tests."""

import pytest


def assert_main_refuses(argv, message, out, capsys) -> None:
    """``python -m benchmarks *argv --out out`` exits, ``message`` on stderr, before it runs (no record written)."""
    from benchmarks.__main__ import main

    with pytest.raises(SystemExit):
        main([*argv, "--out", str(out)])
    assert message in capsys.readouterr().err
    assert not (out / "runs.jsonl").exists()
