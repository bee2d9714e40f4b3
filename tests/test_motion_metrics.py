"""Motion metrics by hand-computed cases, the frames scored, best-of-K and the medoid through
the evaluation's scoring (empire.eval.predictions), and the constant-pose baseline on built
windows."""

import numpy as np
import pytest

from empire.data.schema import load_windows
from empire.eval.motion import constant_pose_baseline, medoid, sample_errors, scored_pairs
from empire.eval.predictions import STAGES, per_window, score_windows, window_record


def _row(truth: np.ndarray, valid: np.ndarray, task: str = "t") -> dict:
    """A window row (the dataset's columns the scoring reads) with ground truth (61, 2, 21, 3)."""
    return {"window_id": f"w{id(truth)}", "task": task, "split": "s", "joints": truth, "arkit_joints": truth,
            "valid": valid}


def _record(row: dict, pred: np.ndarray) -> dict:
    return window_record(row, "", False, pred, medoid(pred), [0.0] * len(STAGES))


def test_errors_by_hand():
    truth = np.zeros((2, 2, 21, 3))
    valid = np.ones((2, 2), bool)
    shifted = truth + np.array([0.01, 0.0, 0.0])  # every joint 10 mm off: wrist too, fingers not
    e = sample_errors(shifted[None], truth, valid)
    assert np.allclose([e["mpjpe"][0], e["wrist"][0], e["finger_relative"][0]], [10.0, 10.0, 0.0])
    one = truth.copy()
    one[0, 0, 5] = [0.021, 0.0, 0.0]  # one joint of one (frame, hand) pair: 21 mm / (4 pairs x 21)
    e = sample_errors(one[None], truth, valid)
    # finger-relative averages joints 1-20 (the wrist's zero is not counted): 21 mm / (4 pairs x 20)
    assert np.allclose([e["mpjpe"][0], e["wrist"][0], e["finger_relative"][0]], [0.25, 0.0, 0.2625])
    assert e["fde"][0] == 0.0  # the changed joint is in frame 0; FDE looks at each hand's last valid frame
    wrist_only = truth.copy()
    wrist_only[:, :, 0] = [0.02, 0.0, 0.0]  # only the wrists 20 mm off: every finger joint is 20 mm off relative
    e = sample_errors(wrist_only[None], truth, valid)
    assert np.allclose([e["wrist"][0], e["finger_relative"][0], e["mpjpe"][0]], [20.0, 20.0, 20.0 / 21])
    last = truth.copy()
    last[1, 1] += [0.0, 0.03, 0.0]  # the right hand's last frame 30 mm off, the left's exact: FDE = (0 + 30) / 2
    assert np.isclose(sample_errors(last[None], truth, valid)["fde"][0], 15.0)
    gap = valid.copy()
    gap[1, 1] = False  # now the right hand's last valid frame is frame 0
    assert np.isclose(sample_errors(last[None], truth, gap)["fde"][0], 0.0)
    valid[0, 0] = False  # an invalid pair does not count
    assert sample_errors(one[None], truth, valid)["mpjpe"][0] == 0.0
    assert np.isnan(sample_errors(one[None], truth, np.zeros((2, 2), bool))["mpjpe"][0])
    with pytest.raises(ValueError, match="do not match"):
        sample_errors(np.zeros((1, 3, 2, 21, 3)), truth, valid)


def test_scored_pairs_are_the_public_scorers():
    """A future (frame, hand) pair counts when the hand is tracked then and in the frame before."""
    valid = np.ones((61, 2), bool)
    valid[0, 0] = False  # the left hand unseen at the observation: its first future frame is not scored
    valid[10, 1] = False  # a one-frame gap: neither the gap nor the frame after it
    pairs = scored_pairs(valid)
    assert pairs.shape == (60, 2)
    assert not pairs[0, 0] and pairs[1:, 0].all()
    assert not pairs[9, 1] and not pairs[10, 1] and pairs[11:, 1].all() and pairs[:9, 1].all()
    # An error only in those unscored frames does not count; the same error one frame later does.
    truth = np.zeros((61, 2, 21, 3))
    pred = np.zeros((1, 60, 2, 21, 3))
    pred[0, 0, 0] = pred[0, 10, 1] = 0.05  # future frame 1 of the left hand, frame 11 of the right
    scores = per_window(_record(_row(truth, valid), pred))
    assert scores["oracle"]["mpjpe"] == 0.0 and scores["oracle"]["fde"] == 0.0
    pred[0, 11, 1] = 0.05
    assert per_window(_record(_row(truth, valid), pred))["oracle"]["mpjpe"] > 0.0


def test_best_of_k_is_an_oracle_and_the_medoid_is_not():
    truth = np.zeros((5, 2, 21, 3))
    offsets = np.array([0.03, -0.01, 0.05])  # samples 3 cm, -1 cm, 5 cm off along x
    pred = truth[None, 1:] + offsets[:, None, None, None, None] * np.array([1.0, 0.0, 0.0])
    record = _record(_row(truth, np.ones((5, 2), bool)), pred)
    scores = per_window(record)
    assert record["oracle"] == 1 and scores["oracle"]["mpjpe"] == pytest.approx(10.0)  # the -1 cm sample
    assert record["deployable"] == medoid(pred) == 0 and scores["deployable"]["mpjpe"] == pytest.approx(30.0)
    assert scores["sample_mean"]["mpjpe"] == pytest.approx(30.0)
    assert scores["oracle"]["mpjpe"] <= scores["deployable"]["mpjpe"] <= 50.0
    summary = score_windows([record])
    assert summary["mpjpe_mm"] == pytest.approx(10.0) and summary["deployable"]["mpjpe_mm"] == pytest.approx(30.0)
    assert summary["num_windows"] == 1 and summary["per_task"]["t"]["sample_mean"]["mpjpe_mm"] == pytest.approx(30.0)


def test_constant_pose_baseline_on_built_windows(built_dataset):
    windows = list(load_windows(built_dataset, columns=["window_id", "task", "split", "joints", "arkit_joints",
                                                         "valid"]))
    still = [_record(w, constant_pose_baseline(w["joints"][0])) for w in windows]
    truth = [_record(w, w["joints"][None, 1:]) for w in windows]
    result = score_windows(still)
    assert set(result["per_task"]) == {w["task"] for w in windows}
    assert result["num_windows"] + result["windows_without_valid_frames"] == len(windows)
    # The hands held still is the constant-pose row, whichever block scores it (those of hands seen now).
    assert result["constant_pose"]["mpjpe_mm"] > 5.0  # the synthetic hands do move
    assert result["constant_pose"]["finger_relative_mpjpe_mm"] < result["constant_pose"]["mpjpe_mm"]
    assert score_windows(truth)["mpjpe_mm"] == 0.0 and score_windows(truth)["deployable"]["mpjpe_mm"] == 0.0
