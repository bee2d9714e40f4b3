"""EgoDex reading, synthetic EgoDex-format data and forecasting windows."""

from empire.data.egodex import (
    HAND_JOINT_SUFFIXES,
    SIDES,
    TRANSFORM_NAMES,
    Recording,
    RecordingError,
    fov_from_intrinsics,
    hand_joint_names,
    list_recordings,
    read_recording,
    recording_names,
    staged_recording,
)
from empire.data.schema import load_windows
from empire.data.windows import RecordingWindows, Skipped, Window, make_window_id, windows_from_recording

__all__ = [
    "HAND_JOINT_SUFFIXES", "SIDES", "TRANSFORM_NAMES", "Recording", "RecordingError", "RecordingWindows",
    "Skipped", "Window", "fov_from_intrinsics", "hand_joint_names", "list_recordings", "load_windows", "make_window_id",
    "read_recording", "recording_names", "staged_recording", "windows_from_recording",
]
