"""Motion metrics by hand-computed cases, best-of-K and the medoid, and the constant-pose
baseline on built windows."""

import numpy as np
import pytest

from empire.data.schema import load_windows
from empire.eval.motion import aggregate, constant_pose_baseline, medoid, sample_errors, window_scores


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


def test_best_of_k_is_an_oracle_and_the_medoid_is_not():
    truth = np.zeros((4, 2, 21, 3))
    offsets = np.array([0.03, -0.01, 0.05])  # samples 3 cm, -1 cm, 5 cm off along x
    pred = truth[None] + offsets[:, None, None, None, None] * np.array([1.0, 0.0, 0.0])
    scores = window_scores(pred, truth, np.ones((4, 2), bool))
    assert scores["best_of_k"]["mpjpe"] == pytest.approx(10.0)  # the -1 cm sample
    assert medoid(pred) == 0 and scores["deployable"]["mpjpe"] == pytest.approx(30.0)  # the middle one
    assert scores["sample_mean"]["mpjpe"] == pytest.approx(30.0)
    assert scores["best_of_k"]["mpjpe"] <= scores["deployable"]["mpjpe"] <= 50.0


def test_constant_pose_baseline_on_built_windows(built_dataset):
    windows = list(load_windows(built_dataset, columns=["task", "joints", "valid"]))
    scores, truth_scores = [], []
    for w in windows:
        future, valid = w["joints"][1:], w["valid"][1:] & w["valid"][:1]  # frames where a hand was and is tracked
        scores.append(window_scores(constant_pose_baseline(w["joints"][0]), future, valid))
        truth_scores.append(window_scores(future[None], future, valid))
    result = aggregate(scores, [w["task"] for w in windows])
    assert set(result["per_task"]) == {w["task"] for w in windows}
    assert result["all"]["windows"] + result["all"]["windows_without_valid_frames"] == len(windows)
    assert result["all"]["best_of_k"]["mpjpe"] > 5.0  # the synthetic hands do move
    assert result["all"]["best_of_k"]["finger_relative"] < result["all"]["best_of_k"]["mpjpe"]
    assert aggregate(truth_scores, [w["task"] for w in windows])["all"]["best_of_k"]["mpjpe"] == 0.0
