"""What every model bundle shares: a JSON file naming its format and version (docs/CHECKPOINTS.md)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


def read_bundle_meta(path: Path, what: str, fmt: str, version: int, hint: str = "") -> dict:
    """`path/<what>.json` parsed, after checking that it exists and holds format `fmt` v`version`."""
    name = f"{what}.json"
    meta_file = Path(path) / name
    if not meta_file.exists():
        raise FileNotFoundError(f"{path} is not a{'n' if what[0] in 'aeiou' else ''} {what} checkpoint (no {name})"
                                f"{'; ' + hint if hint else ''}")
    meta = json.loads(meta_file.read_text())
    if meta.get("format") != fmt or meta.get("version") != version:
        raise ValueError(f"{meta_file}: format {meta.get('format')} v{meta.get('version')}, expected {fmt} v{version}")
    return meta


def planner_fingerprint(bundle: Path | str) -> str:
    """Identifies a planner bundle: its metadata and the size and head of each weight file.

    A cache is only ever extended with plans of the same planner (the job refuses to mix).
    """
    from empire.storage import local_copy

    bundle = local_copy(bundle)
    digest = hashlib.sha256((bundle / "planner.json").read_bytes())
    for path in sorted(bundle.rglob("*.safetensors")):
        with open(path, "rb") as f:
            digest.update(f"{path.relative_to(bundle)}:{path.stat().st_size}".encode())
            digest.update(f.read(1 << 20))
    return digest.hexdigest()[:16]
