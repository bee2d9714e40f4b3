"""`empire predict` (empire/predict.py, docs/PREDICT.md) on the real EgoDex sample videos, read in
place: the command as a user types it (its console module, a subprocess) with the recording's
own intrinsics as K.json and its tracked hands as joints; the Python function with --fov, on a
video that ends before the 5 s and on a still image; forecast.json against PlanThenAct for the
same input and seed; the MP4 decoded with OpenCV; the .rrd read back with Rerun's reader; the
camera estimate of a Depth Anything 3 network; and each user mistake refused in one line with
nothing written."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO
from empire import predict as pr
from test_rerun import one, positions, read_rrd

AT = 0.5  # open_close/1: 171 frames at 30 fps, so the observation (frame 15) has 5 s of video after it
CAPTION = "Open the box and close it again."


def frame_of(video, index: int) -> np.ndarray:
    """The video's frame `index`, RGB, decoded in order (as a player shows it)."""
    import cv2

    capture = cv2.VideoCapture(str(video))
    for _ in range(index + 1):
        ok, bgr = capture.read()
        assert ok
    capture.release()
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def recording(sample_root, name: str):
    """(intrinsics (3, 3), hand joints (T, 2, 21, 3)) of a sample recording, from its HDF5."""
    from empire.data.egodex import read_recording

    with read_recording(sample_root / name) as rec:
        return np.asarray(rec.intrinsics, np.float64), np.asarray(rec.hand_joints(), np.float64)


def served_row(image: np.ndarray, intrinsics: np.ndarray, caption: str, hands: np.ndarray | None) -> dict:
    """The observation row of docs/SERVING.md, built here from its written rule (resize to the
    planner's 640 px width, INTER_AREA; intrinsics scaled; FoV 2 atan(w / 2 fx) of the full image)."""
    import cv2

    height, width = image.shape[:2]
    size = (640, int(round(height * 640 / width)))
    k = intrinsics.copy()
    k[:2] *= np.array([[size[0] / width], [size[1] / height]])
    fov = (2 * math.atan(width / (2 * intrinsics[0, 0])), 2 * math.atan(height / (2 * intrinsics[1, 1])))
    row = {"window_id": "request", "image_jpeg": cv2.resize(image, size, interpolation=cv2.INTER_AREA),
           "fov": np.array(fov, np.float32), "caption": caption, "intrinsics": k}
    if hands is None:
        return {**row, "state": np.zeros((2, 51)), "state_valid": np.zeros(2, bool)}
    return {**row, "state_joints": hands, "state_valid": np.ones(2, bool)}


@pytest.fixture(scope="module")
def model(planner_bundle, actor_bundle, mano_dir, depth_model):
    from empire.inference import PlanThenAct

    return PlanThenAct.load(planner_bundle, actor_bundle, mano_dir, depth_model=str(depth_model))


def models(planner_bundle, actor_bundle, mano_dir, depth_model) -> list[str]:
    return ["--planner", str(planner_bundle), "--actor", str(actor_bundle), "--mano-dir", str(mano_dir),
            "--depth-model", str(depth_model)]


def test_predict_on_a_sample_video_with_its_intrinsics_and_hands(tmp_path, sample_root, planner_bundle, actor_bundle,
                                                                mano_dir, depth_model, model):
    import cv2

    video = sample_root / "open_close" / "1.mp4"
    intrinsics, joints = recording(sample_root, "open_close/1.hdf5")
    frame = int(round(AT * 30))
    (tmp_path / "K.json").write_text(json.dumps(intrinsics.tolist()))
    hands = joints[frame]  # the tracked hands at the observation, as a user with a hand tracker has them
    (tmp_path / "hands.json").write_text(json.dumps({"left": hands[0].tolist(), "right": hands[1].tolist()}))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "empire.console", "predict", "--video", str(video), "--at", str(AT), "--caption",
           CAPTION, "--intrinsics", str(tmp_path / "K.json"), "--hands", str(tmp_path / "hands.json"),
           *models(planner_bundle, actor_bundle, mano_dir, depth_model), "--num-samples", "8", "--seed", "3",
           "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    print(done.stdout)  # what a user sees (pytest -rP shows it)
    assert f"rerun: open with: rerun {out / 'forecast.rrd'}" in done.stdout
    assert "FoV from --intrinsics" in done.stdout

    answer = json.loads((out / "forecast.json").read_text())
    # Frame, units, rate and handedness are named in the file.
    assert answer["format"] == "empire.forecast" and answer["version"] == 1
    assert "camera frame of the observation" in answer["frame"] and answer["length_unit"] == "metres"
    assert answer["fps"] == 12 and answer["horizon_steps"] == 60 and answer["step_times_s"][-1] == 5.0
    assert answer["hands"] == ["left", "right"] and answer["hands_given"] == {"left": True, "right": True}
    assert answer["source"] == {"kind": "video", "path": str(video), "size": [1920, 1080], "at_s": AT,
                                "frame_index": frame, "fps": 30.0}
    camera = answer["camera"]
    assert camera["source"] == "intrinsics"
    np.testing.assert_allclose(camera["intrinsics"], intrinsics, atol=1e-3)
    np.testing.assert_allclose(camera["fov_deg"], [math.degrees(2 * math.atan(960 / intrinsics[0, 0])),
                                                   math.degrees(2 * math.atan(540 / intrinsics[1, 1]))], atol=1e-3)
    got = np.asarray(answer["trajectories"]["joints"])
    assert got.shape == (8, 60, 2, 21, 3) and np.asarray(answer["trajectories"]["states"]).shape == (8, 60, 2, 51)
    best = answer["deployable"]
    np.testing.assert_array_equal(answer["deployable_joints"], got[best])
    assert answer["plan"] and answer["caption"] == CAPTION

    # The same input and seed through PlanThenAct: the same plan and trajectories (the file's
    # numbers have 5 decimals, 10 micrometres).
    expected = model([served_row(frame_of(video, frame), intrinsics, CAPTION, hands)], k=8, seed=3)
    assert answer["plan"] == expected.plans[0] and best == int(expected.deployable[0])
    np.testing.assert_allclose(got, expected.joints[0], atol=1e-5)
    np.testing.assert_allclose(answer["trajectories"]["states"], expected.states[0], atol=1e-5)

    # The MP4: the observation, then one frame per step, all 60 over the video, at 1280 x 720.
    assert answer["video"] == {"file": "forecast.mp4", "frames": 61, "fps": 12, "size": [1280, 720],
                               "steps_over_video": 60, "steps_over_still_image": 0}
    capture = cv2.VideoCapture(str(out / "forecast.mp4"))
    decoded = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        decoded.append(image)
    assert capture.get(cv2.CAP_PROP_FPS) == 12
    capture.release()
    assert len(decoded) == 61 and decoded[0].shape == (720, 1280, 3)
    # Drawn over the video's frame 15 + 2.5 (f + 1): the last frame follows the clip, not the observation.
    last = cv2.resize(frame_of(video, frame + 150), (1280, 720), interpolation=cv2.INTER_AREA)
    still = cv2.resize(frame_of(video, frame), (1280, 720), interpolation=cv2.INTER_AREA)
    shown = cv2.cvtColor(decoded[-1], cv2.COLOR_BGR2RGB).astype(float)
    assert np.abs(shown - last).mean() < np.abs(shown - still).mean()

    # The .rrd: the forecast's joints, its K samples, the video's frames, no ground truth.
    rrd = read_rrd(out / "forecast.rrd")
    assert not [e for e in rrd if "ground_truth" in e]
    assert {e.split("/")[3] for e in rrd if e.startswith("/world/hands/sample_")} == \
        {f"sample_{s}" for s in range(8) if s != best}
    for h, side in enumerate(("left", "right")):
        frames = rrd[f"/world/hands/deployable/{side}"]["frames"]
        assert sorted(frames) == list(range(1, 61))
        for f in (0, 29, 59):
            np.testing.assert_allclose(positions(frames[f + 1]["Points3D:positions"]), got[best, f, h], atol=1e-5)
        np.testing.assert_allclose(positions(rrd[f"/world/hands/current/{side}"]["static"]["Points3D:positions"]),
                                   answer["current_joints"][h], atol=1e-5)
    assert sorted(rrd["/world/camera/image"]["frames"]) == list(range(61))
    assert one(rrd["/plan"]["static"]["TextDocument:text"]) == answer["plan"]
    assert one(rrd["/caption"]["static"]["TextDocument:text"]) == CAPTION
    text = one(rrd["/description"]["static"]["TextDocument:text"])
    assert "No ground truth" in text and "camera stays at the observation's pose" in text


def test_predict_with_a_fov_on_a_video_that_ends_and_on_an_image(tmp_path, sample_root, planner_bundle, actor_bundle,
                                                                mano_dir, depth_model, model):
    """basic_pick_and_place/0 is 126 frames (4.2 s): from 1 s on, steps past 4.17 s are drawn
    over the still observation. The FoV of its intrinsics gives the forecast the intrinsics give
    (its principal point is the image centre); the same frame as an --image, the same again."""
    import cv2

    video = sample_root / "basic_pick_and_place" / "0.mp4"
    intrinsics, _ = recording(sample_root, "basic_pick_and_place/0.hdf5")
    fov = (math.degrees(2 * math.atan(960 / intrinsics[0, 0])), math.degrees(2 * math.atan(540 / intrinsics[1, 1])))
    kwargs = dict(planner=planner_bundle, actor=actor_bundle, mano_dir=mano_dir, depth_model=str(depth_model),
                  num_samples=4, seed=1, model=model)
    by_fov = pr.predict(CAPTION, video=video, at=1.0, fov=fov, out=tmp_path / "fov", **kwargs)
    by_k = pr.predict(CAPTION, video=video, at=1.0, intrinsics=intrinsics, **kwargs)
    assert by_fov.camera["source"] == "fov" and not by_k.files
    np.testing.assert_allclose(by_fov.forecast.joints, by_k.forecast.joints, atol=1e-5)
    steps = sum(int(round((1.0 + f / 12) * 30)) <= 125 for f in range(1, 61))
    assert steps == 38
    assert by_fov.answer["video"]["steps_over_video"] == steps and by_fov.answer["video"]["frames"] == 61
    assert by_fov.answer["hands_given"] == {"left": False, "right": False}
    capture = cv2.VideoCapture(str(tmp_path / "fov" / "forecast.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 61
    capture.release()
    expected = model([served_row(frame_of(video, 30), intrinsics, CAPTION, None)], k=4, seed=1)
    np.testing.assert_allclose(by_fov.answer["trajectories"]["joints"], expected.joints[0], atol=1e-5)

    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), cv2.cvtColor(frame_of(video, 30), cv2.COLOR_RGB2BGR))
    still = pr.predict(CAPTION, image=image, fov=fov, out=tmp_path / "image", **kwargs)
    np.testing.assert_allclose(still.forecast.joints, by_fov.forecast.joints, atol=1e-5)
    assert still.answer["source"] == {"kind": "image", "path": str(image), "size": [1920, 1080]}
    assert still.answer["video"]["steps_over_video"] == 0
    rrd = read_rrd(tmp_path / "image" / "forecast.rrd")
    assert sorted(rrd["/world/camera/image"]["frames"]) == [0]  # the still image only


def refusal(capsys, argv: list[str]) -> str:
    """empire predict's main with argv: exit 2 and one line of the command's on stderr, the last
    (a refusal after the models loaded follows their loading progress bars), returned."""
    with pytest.raises(SystemExit) as stopped:
        pr.main(argv)
    assert stopped.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    ours = [line for line in lines if line.startswith("empire predict: ")]
    assert len(ours) == 1 and lines[-1] == ours[0], lines
    return ours[0]


def test_user_mistakes_end_in_one_line_and_write_nothing(tmp_path, capsys, sample_root, planner_bundle, actor_bundle,
                                                         mano_dir, depth_model):
    import cv2

    out = tmp_path / "out"
    video = str(sample_root / "open_close" / "1.mp4")
    base = ["--caption", CAPTION, *models(planner_bundle, actor_bundle, mano_dir, depth_model), "--out", str(out)]
    line = refusal(capsys, ["--video", str(tmp_path / "clip.mp4"), "--fov", "80", "50", *base])
    assert f"--video {tmp_path / 'clip.mp4'} does not exist" in line
    line = refusal(capsys, ["--video", video, "--at", "9", "--fov", "80", "50", *base])
    assert "--at 9 is past the end of --video" in line and "171 frames at 30 fps" in line and "pass --at from 0" in line
    (tmp_path / "junk.mp4").write_bytes(b"this is not a video")
    line = refusal(capsys, ["--video", str(tmp_path / "junk.mp4"), "--fov", "80", "50", *base])
    assert "--video" in line and "junk.mp4" in line
    empty = tmp_path / "empty.mp4"  # a container OpenCV wrote, with no frame in it
    cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48)).release()
    line = refusal(capsys, ["--video", str(empty), "--fov", "80", "50", *base])
    assert f"--video {empty}" in line and ("no frames" in line or "not a video" in line)
    line = refusal(capsys, ["--video", video, "--fov", "80", "50", "--intrinsics", str(tmp_path / "K.json"), *base])
    assert "--fov H V" in line and "--intrinsics" in line and "not both" in line
    # No FoV, and the tiny depth model (transformers' Depth Anything format) has no camera decoder.
    line = refusal(capsys, ["--video", video, *base])
    assert line.startswith("empire predict: --fov H V is needed") and "does not estimate the camera" in line
    line = refusal(capsys, ["--video", video, "--fov", "80", "500", *base])
    assert "--fov" in line and "between 0 and 180" in line
    (tmp_path / "hands.json").write_text(json.dumps({"left": [[0.0, 0.0, 0.5]] * 20}))
    line = refusal(capsys, ["--video", video, "--fov", "80", "50", "--hands", str(tmp_path / "hands.json"), *base])
    assert "--hands (left.joints) must have shape [21, 3]" in line
    assert not out.exists()


def test_a_depth_anything_3_network_estimates_the_camera(tmp_path, capsys, sample_root, planner_bundle,
                                                         actor_bundle, mano_dir):
    """A DA3 any-view network (here da3-small, random weights) has a camera decoder: the FoV is
    its pose encoding's, the one DA3's own forward turns into intrinsics. Random weights give no
    usable FoV, so the command refuses in one line naming --fov and the estimate."""
    import torch

    from empire.depth.encoder import DepthFeatureEncoder
    from empire.standins.depth import save_tiny_da3

    da3 = save_tiny_da3(tmp_path / "da3-small")
    assert pr.camera_decoder(str(da3)) == (True, "")
    encoder = DepthFeatureEncoder(str(da3), grid=16)
    image = frame_of(sample_root / "open_close" / "1.mp4", 15)
    horizontal, vertical = pr.estimate_fov(encoder, image)
    # DA3's own forward on the same input (504 x 280: long side 504, multiples of 14).
    import cv2

    from empire.depth.encoder import IMAGENET_MEAN, IMAGENET_STD

    x = (cv2.resize(image, (504, 280), interpolation=cv2.INTER_AREA).astype(np.float32) / 255 - IMAGENET_MEAN) / \
        IMAGENET_STD
    with torch.no_grad():
        k = encoder.model(torch.from_numpy(x).permute(2, 0, 1)[None, None]).intrinsics[0, 0].numpy()
    np.testing.assert_allclose([horizontal, vertical], [2 * math.atan(252 / k[0, 0]), 2 * math.atan(140 / k[1, 1])],
                               atol=1e-4)
    metric = tmp_path / "da3metric"  # the paper's DA3METRIC-LARGE: no camera decoder (config alone)
    metric.mkdir()
    (metric / "config.json").write_text(json.dumps({"model_name": "da3metric-large"}))
    assert pr.camera_decoder(str(metric)) == (False, f"--depth-model {metric} (da3metric-large) has no camera decoder")

    out = tmp_path / "out"
    line = refusal(capsys, ["--video", str(sample_root / "open_close" / "1.mp4"), "--at", "0.5", "--caption", CAPTION,
                            "--planner", str(planner_bundle), "--actor", str(actor_bundle), "--mano-dir",
                            str(mano_dir), "--depth-model", str(da3), "--out", str(out)])
    assert line.startswith("empire predict: --fov H V is needed: the camera estimate of --depth-model") and \
        f"({math.degrees(horizontal):.2f} x {math.degrees(vertical):.2f} degrees)" in line
    assert not out.exists()


def test_the_console_names_its_commands():
    done = subprocess.run([sys.executable, "-m", "empire.console", "predict", "--help"], capture_output=True,
                          text=True, timeout=120, cwd=REPO, check=False)
    assert done.returncode == 0 and "--video" in done.stdout and "--fov H V" in done.stdout
    from empire.console import COMMANDS, main

    assert COMMANDS["predict"][0] == "empire.predict" and main(["--help"]) == 0
    with pytest.raises(SystemExit):
        main(["nosuch"])
