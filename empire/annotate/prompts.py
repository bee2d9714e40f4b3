"""The paper's three annotation prompts (appendix "Data-Annotation Prompts"), versioned data.

Files `prompts/<name>_v<N>.txt` hold the text verbatim (LaTeX markup removed); a prompt's
version is recorded with every answer, so a change of wording is a new file, never an edit.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

PROMPTS_DIR = Path(__file__).parent / "prompts"
NAMES = ("caption", "plan", "consistency")


@lru_cache(maxsize=None)
def load_prompt(name: str, version: int = 1) -> str:
    path = PROMPTS_DIR / f"{name}_v{version}.txt"
    if not path.exists():
        raise FileNotFoundError(f"no prompt {name!r} version {version} ({path})")
    return path.read_text().strip()


def prompt_id(name: str, version: int = 1) -> str:
    return f"{name}_v{version}"


def caption_prompt(version: int = 1) -> str:
    return load_prompt("caption", version)


def plan_prompt(caption: str, version: int = 1) -> str:
    return load_prompt("plan", version).replace("{caption}", caption)


def consistency_prompt(caption: str, plan: str, version: int = 1) -> str:
    return load_prompt("consistency", version).replace("{caption}", caption).replace("{plan}", plan)
