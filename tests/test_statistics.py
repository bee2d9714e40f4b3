"""Normalisation statistics (empire.data.statistics): moments of shards merged with Chan's
formula equal the moments of the whole; the build's parts and a representation's batches give
the statistics of all their windows; statistics.json written before M2 still reads."""

import json

import numpy as np
import pytest

from empire.data.build import normalisation_statistics, state_moments
from empire.data.statistics import STD_FLOOR, Moments, NormalisationStatistics, merged
from empire.hands.representation import representation
from empire.models.actor import Normaliser


def _windows(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """States (n, 61, 2, 51) far from zero against their spread (translations in metres at ~2 m,
    millimetre motion), with tracking gaps and a left hand never seen in the first windows."""
    rng = np.random.default_rng(seed)
    states = rng.normal(0.0, 0.3, (n, 61, 2, 51))
    states[..., :3] = 2.0 + rng.normal(0.0, 1e-3, (n, 61, 2, 3))
    valid = rng.random((n, 61, 2)) > 0.2
    valid[:3, :, 0] = False
    return states, valid


def _whole(x: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """count, mean and population variance per hand and dimension, computed directly."""
    x, valid = x.reshape(-1, *x.shape[-2:]), valid.reshape(-1, valid.shape[-1])
    count = valid.sum(0)
    mean = np.stack([x[valid[:, h], h].mean(0) for h in range(x.shape[1])])
    var = np.stack([x[valid[:, h], h].var(0) for h in range(x.shape[1])])
    return count, mean, var


def test_merged_shards_equal_the_whole():
    states, valid = _windows(40)
    x, m = states[:, 1:], valid[:, 1:]
    count, mean, var = _whole(x, m)
    # Uneven shards, one of them with no valid left hand, one empty, merged in a scrambled order.
    bounds = [0, 2, 3, 3, 17, 40]
    shards = [Moments.of(x[a:b], m[a:b]) for a, b in zip(bounds, bounds[1:])]
    for order in (range(len(shards)), [3, 0, 4, 2, 1]):
        total = merged(shards[i] for i in order)
        np.testing.assert_array_equal(total.count, count)
        np.testing.assert_allclose(total.mean, mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(total.m2 / total.count[:, None], var, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(total.std, np.sqrt(var), rtol=1e-9)
    # The translations' spread (1 mm at 2 m) survives: E[x^2] - E[x]^2 in float32 would not.
    assert np.allclose(total.std[:, :3], 1e-3, rtol=0.1)


def test_a_hand_never_seen_is_not_scaled():
    states, valid = _windows(3)
    stats = Moments.of(states[:, 1:], valid[:, 1:])
    assert stats.count[0] == 0 and np.all(stats.mean[0] == 0) and np.all(stats.std[0] == 1.0)
    still = Moments.of(np.ones((4, 2, 5)), np.ones((4, 2), bool))  # never moves: the floor, not 0
    assert np.all(still.std == STD_FLOOR)


def test_the_builds_parts_merge_into_the_statistics_of_all_windows():
    """Parts as PartWriter writes them (JSON) merged by the build's driver = one part of everything."""
    states, valid = _windows(30, seed=1)
    parts = [json.loads(json.dumps(state_moments(states[a:b], valid[a:b]).moments()))
             for a, b in ((0, 7), (7, 8), (8, 30))]
    ours = normalisation_statistics(parts)
    whole = state_moments(states, valid).to_json()
    for kind, frames in (("state", np.s_[:, :1]), ("action", np.s_[:, 1:])):
        count, mean, var = _whole(states[frames], valid[frames])
        assert ours[kind]["count"] == count.tolist() == whole[kind]["count"]
        np.testing.assert_allclose(ours[kind]["mean"], mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ours[kind]["std"], np.maximum(np.sqrt(var), STD_FLOOR), rtol=1e-9)
        np.testing.assert_allclose(ours[kind]["std"], whole[kind]["std"], rtol=1e-9)


@pytest.mark.parametrize("name", ["absolute", "rot6d", "delta_euler"])
def test_a_representations_batches_merge_into_the_statistics_of_all_windows(name):
    rep = representation(name)
    states, valid = _windows(12, seed=2)
    states[..., 3:] *= 0.5  # rotations well inside axis-angle's range
    batched = rep.statistics((states[i:i + 5], valid[i:i + 5]) for i in range(0, 12, 5))
    state, actions = rep.encode(states, valid)
    for kind, x, m in (("state", state, valid[:, 0]), ("action", actions, valid[:, 1:])):
        count, mean, var = _whole(x, m)
        np.testing.assert_array_equal(getattr(batched, kind).count, count)
        np.testing.assert_allclose(batched.mean(kind), mean, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(batched.std(kind), np.maximum(np.sqrt(var), STD_FLOOR), rtol=1e-8)
    assert batched.representation == name and batched.dim == rep.dim and batched.extra["windows"] == 12


def test_statistics_json_round_trips_and_older_files_read():
    states, valid = _windows(10, seed=3)
    stats = representation("absolute").statistics([(states, valid)])
    on_disk = json.loads(json.dumps(stats.to_json()))
    assert {"mean", "std", "count", "m2"} <= set(on_disk["action"]) and on_disk["representation"] == "absolute"
    again = NormalisationStatistics.from_json(on_disk)
    for kind in ("state", "action"):
        np.testing.assert_allclose(again.std(kind), stats.std(kind), rtol=1e-12)
        np.testing.assert_array_equal(again.mean(kind), stats.mean(kind))
    # A statistics.json of before M2 (mean, std, count only) normalises as it did then.
    older = {kind: {k: on_disk[kind][k] for k in ("mean", "std", "count")} for kind in ("state", "action")}
    z, x = Normaliser(older), np.asarray(on_disk["action"]["mean"]) + np.asarray(on_disk["action"]["std"])
    import torch

    # (float32, as the actor normalises: 2 m +- 1 mm keeps ~4 digits of the millimetre)
    np.testing.assert_allclose(z.normalise(torch.tensor(x, dtype=torch.float32), "action").numpy(), 1.0, rtol=1e-3)
    # A build part of before M2 (sum, sum_sq) still merges with one of today.
    a, b = state_moments(states[:4], valid[:4]), state_moments(states[4:], valid[4:])
    old = {}
    for kind in ("state", "action"):
        m = getattr(a, kind)
        old[kind] = {"count": m.count.tolist(), "sum": (m.mean * m.count[:, None]).tolist(),
                     "sum_sq": (m.m2 + m.count[:, None] * m.mean ** 2).tolist()}
    mixed = normalisation_statistics([old, b.moments()])
    whole = state_moments(states, valid).to_json()
    for kind in ("state", "action"):
        np.testing.assert_allclose(mixed[kind]["std"], whole[kind]["std"], rtol=1e-6)
    with pytest.raises(ValueError, match="without \\['action'\\]"):
        NormalisationStatistics.from_json({"state": on_disk["state"]})
