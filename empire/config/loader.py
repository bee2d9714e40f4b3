"""Load an `EmpireConfig` from a preset name or a YAML path, plus `key=value` overrides.

Rules:
- A YAML file may name a parent with `inherit: NAME|PATH`; the child's keys replace the
  parent's, section by section.
- Strings may hold `${VAR}` (an environment variable); an unset variable fails loudly.
- Every key must be a field of the typed config; an unknown one fails with the closest name.
- Values are checked against the field's type (ints where ints are declared, and so on).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import re
import typing
from pathlib import Path
from typing import Any

import yaml

from empire.config.schema import EmpireConfig

PRESETS_DIR = Path(__file__).parent / "presets"
_ENV_PATTERN = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


class ConfigError(ValueError):
    """A config file, preset or override that does not fit the typed config."""


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml"))


def _resolve_source(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> Path:
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml"):
        if not candidate.is_absolute() and relative_to is not None and not candidate.exists():
            candidate = relative_to / candidate
        if not candidate.exists():
            raise ConfigError(f"config file {candidate} does not exist")
        return candidate
    preset = PRESETS_DIR / f"{name_or_path}.yaml"
    if not preset.exists():
        names = available_presets()
        close = difflib.get_close_matches(str(name_or_path), names, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(f"unknown preset '{name_or_path}' (presets: {', '.join(names)}){hint}")
    return preset


def _expand_env(value: Any, where: str) -> Any:
    if isinstance(value, str):
        def substitute(match: re.Match) -> str:
            var = match.group(1)
            if var not in os.environ:
                raise ConfigError(f"{where}: environment variable ${{{var}}} is not set")
            return os.environ[var]

        return _ENV_PATTERN.sub(substitute, value)
    if isinstance(value, dict):
        return {k: _expand_env(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [_expand_env(v, where) for v in value]
    return value


def _merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_yaml_chain(source: Path, seen: tuple[Path, ...] = ()) -> dict:
    if source.resolve() in seen:
        raise ConfigError(f"config inheritance cycle through {source}")
    with open(source) as f:
        raw = yaml.safe_load(f) or {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: top level must be a mapping, got {type(raw).__name__}")
    parent_name = raw.pop("inherit", None)
    if parent_name is None:
        return raw
    parent = _resolve_source(parent_name, relative_to=source.parent)
    return _merge(_read_yaml_chain(parent, seen + (source.resolve(),)), raw)


def _unknown_key(key: str, valid: list[str], where: str) -> ConfigError:
    close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    hint = f"; did you mean '{where}{close[0]}'?" if close else f"; valid keys: {', '.join(valid)}"
    return ConfigError(f"unknown config key '{where}{key}'{hint}")


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    """Check `value` against a field annotation; tuples are accepted from YAML lists."""
    origin = typing.get_origin(annotation)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} items, got {value!r}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported field type {annotation}")


def _build(cls: type, values: dict, where: str = "") -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f"'{where.rstrip('.')}' must be a mapping, got {values!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in values.items():
        if key not in names:
            raise _unknown_key(key, names, where)
        annotation = hints[key]
        if dataclasses.is_dataclass(annotation):
            kwargs[key] = _build(annotation, value, f"{where}{key}.")
        else:
            kwargs[key] = _coerce(value, annotation, f"{where}{key}")
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise ConfigError(str(e)) from e


def build_dataclass(cls: type, values: dict, where: str = "") -> Any:
    """One config section from a plain dict (e.g. the `planner` saved in a checkpoint)."""
    return _build(cls, values, f"{where}." if where else "")


def _apply_override(tree: dict, override: str) -> None:
    if "=" not in override:
        raise ConfigError(f"override '{override}' is not of the form key=value")
    dotted, raw = override.split("=", 1)
    keys = dotted.strip().split(".")
    node = tree
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override '{override}': '{key}' is not a section")
    node[keys[-1]] = yaml.safe_load(raw) if raw.strip() else ""


def load_config(name_or_path: str | os.PathLike = "tiny", overrides: list[str] | None = None) -> EmpireConfig:
    """Resolve a preset or YAML file with its parents, environment variables and overrides."""
    source = _resolve_source(name_or_path)
    tree = _read_yaml_chain(source)
    for override in overrides or []:
        _apply_override(tree, override)
    tree = _expand_env(tree, source.stem)
    tree.setdefault("preset", source.stem)
    return _build(EmpireConfig, tree)


def row_fields(path: str | os.PathLike) -> dict[str, Any]:
    """The dotted fields a config file sets itself (its `inherit` chain left out): what a
    paper-table row (configs/paper/) changes. A row file must inherit the paper preset."""
    raw = yaml.safe_load(Path(path).read_text()) or {}
    if raw.pop("inherit", None) != "paper":
        raise ConfigError(f"{path}: a table row must say `inherit: paper`")

    def flat(tree: dict, prefix: str = "") -> dict:
        out = {}
        for key, value in tree.items():
            out.update(flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
        return out

    return flat(raw)


def row_overrides(path: str | os.PathLike, skip: tuple[str, ...] = ()) -> list[str]:
    """A row's fields as `key=value` overrides onto another preset (the tiny runs of a paper
    row: `load_config("tiny", row_overrides(row, skip=("data.",)))`), fields under `skip` left out."""
    return [f"{k}={json.dumps(v)}" for k, v in row_fields(path).items() if not k.startswith(skip)]


def config_to_dict(cfg: Any) -> dict:
    def plain(value: Any) -> Any:
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(cfg))


def config_yaml(cfg: EmpireConfig) -> str:
    """The resolved config (every field, no inheritance) as YAML, so an output can be rebuilt."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def save_config(cfg: EmpireConfig, path: str | os.PathLike) -> Path:
    """Write `config_yaml(cfg)` to a local file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(config_yaml(cfg))
    return path
