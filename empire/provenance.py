"""What a dataset or a checkpoint was made from: the MANO model, the depth encoder, the data source.

Each job that consumes one of these assets records it as `{"path": ..., "fingerprint": ...}`
(docs/DATA_SCHEMA.md, docs/CHECKPOINTS.md): the absolute path as passed (or the hub id), and a
content fingerprint, so two runs can be told apart even when the same folder name held other
files. The fingerprint hashes each file's relative path, its size and its first MiB: cheap on a
1.3 GB depth checkpoint, and it changes with any re-export.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from empire.hands.mano import SIDE_FILES, find_mano_file

HEAD_BYTES = 1 << 20


def fingerprint(path: os.PathLike | str, pattern: str = "*") -> str:
    """16 hex digits over the files under `path` matching `pattern` (or the file itself)."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob(pattern) if p.is_file())
    digest = hashlib.sha256()
    for file in files:
        name = file.name if file == path else str(file.relative_to(path))
        digest.update(f"{name}:{file.stat().st_size}\n".encode())
        with open(file, "rb") as f:
            digest.update(f.read(HEAD_BYTES))
    return digest.hexdigest()[:16]


def _hub_snapshot(repo_id: str) -> Path | None:
    """A hub id's snapshot in the local cache, if there is one (never the network)."""
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(repo_id, local_files_only=True))
    except Exception:  # noqa: BLE001 - not cached, not a valid id, or no huggingface_hub: no fingerprint
        return None


def asset(path_or_id: os.PathLike | str, pattern: str = "*") -> dict:
    """`{"path", "fingerprint"}` of a local folder or file, or of a hub id (its cached snapshot)."""
    from empire.storage import is_uri, local_copy

    text = str(path_or_id)
    if is_uri(text):
        return {"path": text, "fingerprint": fingerprint(local_copy(text), pattern)}
    local = Path(text).expanduser()
    if local.exists():
        return {"path": str(local.resolve()), "fingerprint": fingerprint(local, pattern)}
    snapshot = _hub_snapshot(text)
    return {"path": text, "fingerprint": fingerprint(snapshot, pattern) if snapshot else None}


def mano_asset(mano_dir: os.PathLike | str) -> dict:
    """The MANO model as used: only the two hand files count (a folder may hold other things)."""

    files = {side: find_mano_file(mano_dir, side) for side in SIDE_FILES}
    digest = hashlib.sha256("".join(fingerprint(files[s]) for s in sorted(files)).encode()).hexdigest()[:16]
    from empire.storage import location

    return {"path": location(mano_dir), "fingerprint": digest}


def data_source(data_root) -> str:
    """`synthetic` (empire.data.synthetic wrote it) or `egodex` (recordings from anywhere else);
    `data_root` a folder, a filesystem URI or a Store."""
    from empire.storage import as_store

    return "synthetic" if as_store(data_root).is_file("synthetic.json") else "egodex"


def dataset_provenance(dataset: os.PathLike | str) -> dict:
    """The build's provenance, followed through an annotated dataset to the dataset it came from;
    `{}` for a dataset built before provenance was recorded."""
    from empire.storage import as_store

    store = as_store(dataset)
    if not store.is_file("manifest.json"):
        return {}
    meta = store.read_json("manifest.json")
    if "provenance" in meta:
        return meta["provenance"]
    return dataset_provenance(meta["dataset"]) if meta.get("dataset") else {}


def config_with_assets(cfg, provenance: dict):
    """`cfg` naming the MANO folder and depth encoder that `provenance` records (the config
    saved beside a run then says what its data were made with, not the preset's defaults)."""
    from dataclasses import replace

    hands, planner = cfg.hands, cfg.planner
    if provenance.get("mano"):
        hands = replace(hands, mano_dir=provenance["mano"]["path"])
    if provenance.get("depth_encoder"):
        planner = replace(planner, depth_encoder=provenance["depth_encoder"]["path"])
    return replace(cfg, hands=hands, planner=planner)
