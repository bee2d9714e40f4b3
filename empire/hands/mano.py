"""MANO model files: loading the official `MANO_RIGHT.pkl` / `MANO_LEFT.pkl` without chumpy.

The official pickles (Python 2, latin-1) hold chumpy `Ch` objects and a scipy sparse
`J_regressor`. Unpickling maps every chumpy class to a stand-in that keeps the pickled state;
the array is the state's `x`. No chumpy import is needed. Files of plain numpy arrays (what
`empire.standins.mano` writes, and what converted releases ship) load the same way.

The official left model's `shapedirs[:, 0, :]` has the wrong sign (smplx issue #48); `load_mano`
flips it so that the left model is the mirror image of the right for every beta.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MANO_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f",
             "hands_components", "hands_mean")
MANO_SHAPES = {"v_template": (778, 3), "shapedirs": (778, 3, 10), "posedirs": (778, 3, 135),
               "J_regressor": (16, 778), "weights": (778, 16), "kintree_table": (2, 16), "f": (1538, 3),
               "hands_components": (45, 45), "hands_mean": (45,)}
# Fingertip vertices (thumb, index, middle, ring, pinky), appended as joints 16..20.
FINGERTIP_VERTICES = (744, 320, 443, 554, 671)
# MANO's 16 joints + 5 tips -> the 21-joint OpenPose order of the EgoDex reader.
MANO_TO_OPENPOSE = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
SIDE_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}


class ManoFileError(ValueError):
    """A MANO file that is missing or not in the official format; the message names it."""


class _ChumpyStandIn:
    """Receives a pickled chumpy object's state; `value` is its array."""

    def __setstate__(self, state: Any) -> None:
        self.state = state

    @property
    def value(self) -> np.ndarray:
        state = self.state if isinstance(self.state, dict) else {}
        if "x" not in state:
            raise ManoFileError(f"a chumpy object without an 'x' array (keys {sorted(state)})")
        return np.asarray(state["x"])


class _ManoUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if module.split(".")[0] == "chumpy":
            return _ChumpyStandIn
        return super().find_class(module, name)


def _to_numpy(value: Any) -> Any:
    if isinstance(value, _ChumpyStandIn):
        return value.value
    if hasattr(value, "toarray"):  # scipy sparse
        return np.asarray(value.toarray())
    return value


def load_mano_pickle(path: os.PathLike | str) -> dict[str, np.ndarray]:
    """The nine MANO arrays of one file, as numpy, checked against the official shapes."""
    path = Path(path)
    if not path.exists():
        raise ManoFileError(f"MANO file {path} does not exist (pass the folder holding "
                            f"{' and '.join(SIDE_FILES.values())} as --mano-dir)")
    with open(path, "rb") as f:
        try:
            raw = _ManoUnpickler(f, encoding="latin1").load()
        except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
            raise ManoFileError(f"MANO file {path} cannot be unpickled ({type(e).__name__}: {e})") from e
    if not isinstance(raw, dict):
        raise ManoFileError(f"MANO file {path} holds a {type(raw).__name__}, not a dict")
    missing = [k for k in MANO_KEYS if k not in raw]
    if missing:
        raise ManoFileError(f"MANO file {path} lacks {', '.join(missing)}")
    out = {}
    for key in MANO_KEYS:
        value = np.asarray(_to_numpy(raw[key]))
        if value.shape != MANO_SHAPES[key]:
            raise ManoFileError(f"MANO file {path}: {key} has shape {value.shape}, expected {MANO_SHAPES[key]}")
        out[key] = value
    return out


@dataclass(frozen=True)
class ManoModel:
    """One hand's MANO arrays (float64; `J_regressor` dense) and its side."""

    side: str
    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray  # (16,) parent index, -1 for the root
    faces: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray

    @property
    def rest_joints(self) -> np.ndarray:
        """(16, 3) joints of the mean shape (beta = 0)."""
        return self.J_regressor @ self.v_template


def find_mano_file(mano_dir: os.PathLike | str, side: str) -> Path:
    """`MANO_<SIDE>.pkl` in `mano_dir` (a folder, or a filesystem URI copied to this node once:
    empire.storage.local_copy) or its `mano/` subfolder (the smplx layout)."""
    from empire.storage import local_copy

    try:
        folder = local_copy(mano_dir)
    except FileNotFoundError:
        folder = None
    for candidate in ((folder / SIDE_FILES[side], folder / "mano" / SIDE_FILES[side]) if folder else ()):
        if candidate.exists():
            return candidate
    raise ManoFileError(f"no {SIDE_FILES[side]} in {mano_dir} or its mano/ folder; pass the MANO model "
                        f"folder as --mano-dir (or generate a stand-in: python -m empire.standins.mano)")


def check_mano_dir(mano_dir: os.PathLike | str, argument: str = "--mano-dir") -> None:
    """Before any work, in the driver (a load in a Ray actor comes back wrapped by Ray): both
    hand files are in `mano_dir` (a folder or a URI), else one `UserError` naming `argument`,
    the file and the fix (docs/ERRORS.md). MANO is licence-gated: never a hub id."""
    from empire.errors import UserError

    try:
        for side in SIDE_FILES:
            find_mano_file(mano_dir, side)
    except Exception as e:  # noqa: BLE001 - the loader's message names the file and the fix
        raise UserError(f"{argument}: {e}") from None


def load_mano(mano_dir: os.PathLike | str, side: str) -> ManoModel:
    if side not in SIDE_FILES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    arrays = load_mano_pickle(find_mano_file(mano_dir, side))
    shapedirs = arrays["shapedirs"].astype(np.float64).copy()
    if side == "left":
        shapedirs[:, 0, :] *= -1.0  # the official left file's sign error (smplx #48)
    parents = arrays["kintree_table"][0].astype(np.int64).copy()
    parents[0] = -1
    return ManoModel(
        side=side,
        v_template=arrays["v_template"].astype(np.float64),
        shapedirs=shapedirs,
        posedirs=arrays["posedirs"].astype(np.float64),
        J_regressor=arrays["J_regressor"].astype(np.float64),
        weights=arrays["weights"].astype(np.float64),
        parents=parents,
        faces=arrays["f"].astype(np.int64),
        hands_components=arrays["hands_components"].astype(np.float64),
        hands_mean=arrays["hands_mean"].astype(np.float64),
    )
