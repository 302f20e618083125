"""Running observation statistics: exact merges (Chan et al.), normalisation on hand data, export."""

import numpy as np
import pytest
import torch

from pg_ext.core.normalization import RunningObservationStats, merge_moments


def _data(n=1000, dim=4, seed=0):
    rng = np.random.default_rng(seed)
    # A large offset exercises the stability of the merge (a naive sum-of-squares loses digits).
    return 1e3 + rng.normal(scale=[0.5, 1.0, 2.0, 3.0][:dim], size=(n, dim))


def test_merged_halves_equal_the_whole():
    data = _data()
    left = RunningObservationStats(4).update(data[:300])
    right = RunningObservationStats(4).update(data[300:])
    merged = left.merge(right)
    assert merged.count == 1000
    np.testing.assert_allclose(merged.mean, data.mean(axis=0), rtol=0, atol=1e-10)
    np.testing.assert_allclose(merged.var, data.var(axis=0), rtol=0, atol=1e-10)
    # merge is pure: the inputs still hold their own halves
    assert left.count == 300 and right.count == 700
    np.testing.assert_allclose(left.mean, data[:300].mean(axis=0), rtol=0, atol=1e-10)


def test_merge_of_many_workers_in_any_order_equals_the_whole():
    data = _data(n=997)
    parts = np.array_split(data, [5, 100, 101, 600])  # uneven, one of size 1
    workers = [RunningObservationStats(4).update(p) for p in parts]
    tree = workers[0].merge(workers[1]).merge(workers[2].merge(workers[3].merge(workers[4])))
    chain = workers[4]
    for w in workers[3::-1]:
        chain = chain.merge(w)
    for stats in (tree, chain):
        assert stats.count == 997
        np.testing.assert_allclose(stats.mean, data.mean(axis=0), rtol=0, atol=1e-10)
        np.testing.assert_allclose(stats.var, data.var(axis=0), rtol=0, atol=1e-10)


def test_one_observation_at_a_time_welford_equals_the_batch():
    data = _data(n=200, dim=3, seed=1)
    stats = RunningObservationStats(3)
    for row in data:
        stats.update(row)
    assert stats.count == 200
    np.testing.assert_allclose(stats.mean, data.mean(axis=0), rtol=0, atol=1e-10)
    np.testing.assert_allclose(stats.var, data.var(axis=0), rtol=0, atol=1e-10)


def test_merge_moments_with_an_empty_side_returns_the_other():
    count, mean, var = merge_moments(0, np.zeros(2), np.ones(2), 3, np.array([1.0, 2.0]), np.array([0.5, 0.25]))
    assert count == 3
    np.testing.assert_array_equal(mean, [1.0, 2.0])
    np.testing.assert_array_equal(var, [0.5, 0.25])
    empty = RunningObservationStats(2)
    full = RunningObservationStats(2).update([[1.0, 2.0], [3.0, 6.0]])
    for merged in (empty.merge(full), full.merge(empty)):
        assert merged.count == 2
        np.testing.assert_array_equal(merged.mean, [2.0, 4.0])
        np.testing.assert_array_equal(merged.var, [1.0, 4.0])


def test_merge_moments_hand_computed():
    # {0, 2} (mean 1, var 1) and {4} (mean 4, var 0) -> {0, 2, 4}: mean 2, var 8/3
    count, mean, var = merge_moments(2, 1.0, 1.0, 1, 4.0, 0.0)
    assert count == 3
    assert mean == pytest.approx(2.0, abs=1e-15)
    assert var == pytest.approx(8.0 / 3.0, abs=1e-15)


def test_normalize_on_hand_data_numpy_and_torch():
    stats = RunningObservationStats(2).update([[1.0, 2.0], [3.0, 6.0]])  # mean [2, 4], std [1, 2]
    np.testing.assert_allclose(stats.std, [1.0, 2.0], atol=1e-15)
    np.testing.assert_allclose(stats.normalize([[5.0, 0.0], [2.0, 4.0]]), [[3.0, -2.0], [0.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(stats.normalize([5.0, 0.0], clip=2.5), [2.5, -2.0], atol=1e-15)
    out = stats.normalize(torch.tensor([[5.0, 0.0]]), clip=1.5)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    torch.testing.assert_close(out, torch.tensor([[1.5, -1.5]]))


def test_normalize_before_any_data_is_the_identity():
    stats = RunningObservationStats(3)
    assert stats.count == 0
    np.testing.assert_array_equal(stats.normalize([1.0, -2.0, 3.0]), [1.0, -2.0, 3.0])


def test_std_is_floored_for_a_constant_coordinate():
    stats = RunningObservationStats(2, std_floor=1e-3).update([[1.0, 5.0], [3.0, 5.0]])
    np.testing.assert_allclose(stats.std, [1.0, 1e-3], atol=1e-15)
    np.testing.assert_allclose(stats.normalize([2.0, 5.002]), [0.0, 2.0], atol=1e-9)


def test_state_dict_round_trip_is_plain_arrays_and_exact():
    stats = RunningObservationStats((2, 3), std_floor=1e-6).update(_data(n=50, dim=3).reshape(25, 2, 3))
    state = stats.state_dict()
    assert set(state) == {"count", "mean", "var", "std_floor"}
    assert all(type(v) is np.ndarray for v in state.values())
    assert int(state["count"]) == 25
    restored = RunningObservationStats((2, 3)).load_state_dict(state)
    assert restored.count == 25 and restored.std_floor == 1e-6
    np.testing.assert_array_equal(restored.mean, stats.mean)
    np.testing.assert_array_equal(restored.var, stats.var)
    obs = _data(n=4, dim=3, seed=3).reshape(2, 2, 3)
    np.testing.assert_array_equal(restored.normalize(obs), stats.normalize(obs))
    state["mean"][:] = 0.0  # the export is a copy
    assert np.all(stats.mean != 0.0)


def test_bad_input_is_rejected_with_a_clear_error():
    stats = RunningObservationStats(2)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        stats.update(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="observation 1 of the batch"):
        stats.update([[0.0, 0.0], [np.nan, 1.0]])
    assert stats.count == 0  # a rejected batch changes nothing
    with pytest.raises(ValueError, match="cannot merge"):
        stats.merge(RunningObservationStats(3))
    with pytest.raises(ValueError, match="end with shape"):
        stats.normalize(np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        stats.load_state_dict({"count": 1, "mean": np.zeros(3), "var": np.ones(3)})
