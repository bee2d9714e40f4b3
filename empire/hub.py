"""Models named by a Hugging Face hub id, a folder or a URI: one line when one is not here.

Every model load (the planner's PaliGemma base, the depth encoder, the annotation models) runs
inside `model_load(argument, where)`, which turns what huggingface_hub and transformers raise
when the model cannot be loaded here into one `UserError` naming the argument, the id and the
fix (docs/ERRORS.md):

- not in the local cache and the hub cannot be reached (HF_HUB_OFFLINE, no network):
  `LocalEntryNotFoundError`, `OfflineModeIsEnabled`, connection errors;
- a gated repository this machine has no access to (`GatedRepoError`, 401/403);
- no such repository (`RepositoryNotFoundError`, an id that is not valid);
- a local folder that is not a model folder (no config.json, no weights: the `OSError` of
  `from_pretrained`).

A load inside a Ray actor (the dataset build's depth pool, the annotation pool, the training
workers) would come back wrapped by Ray, so each job also calls `check_model(argument, where)`
in the driver, before any Ray work: a local folder must hold config.json, a URI must name such
a folder (empire.storage.local_copy), and a hub id must be in the local Hugging Face cache, or
else the hub must answer for it (its access check: no download); otherwise the job is refused
at once with the same line.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

from empire.errors import UserError

logger = logging.getLogger("empire.hub")

HUB = "https://huggingface.co"
# A network failure under whatever HTTP client huggingface_hub uses (httpx, requests, sockets).
_NETWORK_ERRORS = {"ConnectError", "ConnectTimeout", "ReadTimeout", "Timeout", "TimeoutException",
                   "TransportError", "NetworkError", "ProxyError", "SSLError", "gaierror"}


def download_command(repo_id: str) -> str:
    """The command that downloads a hub model into a folder, for the installed huggingface_hub
    (`hf` from 1.0 on, `huggingface-cli` before)."""
    try:
        from importlib.metadata import version

        major = int(version("huggingface-hub").split(".")[0])
    except Exception:  # noqa: BLE001 - not installed or an odd version string: the long-standing name
        major = 0
    return f"{'hf' if major >= 1 else 'huggingface-cli'} download {repo_id} --local-dir DIR"


def fix(repo_id: str) -> str:
    return f"download it with '{download_command(repo_id)}' and pass DIR, or pass a local folder"


def is_hub_id(where) -> bool:
    """A value that names a hub repository: not a URI, not an existing path, not written as a
    path (absolute, ./, ~), and a valid repo id (`name` or `namespace/name`)."""
    from empire.storage import is_uri

    text = str(where)
    if not text or is_uri(text) or text.startswith(("/", ".", "~")) or Path(text).expanduser().exists():
        return False
    try:
        from huggingface_hub.utils import validate_repo_id

        validate_repo_id(text)
    except Exception:  # noqa: BLE001 - HFValidationError (or no huggingface_hub): not an id
        return False
    return True


def _chain(error: BaseException) -> list[BaseException]:
    seen: list[BaseException] = []
    while error is not None and all(error is not e for e in seen):
        seen.append(error)
        error = error.__cause__ or error.__context__
    return seen


def _names(error: BaseException) -> set[str]:
    return {c.__name__ for c in type(error).__mro__}


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0][:200]}" if text else type(error).__name__


def _offline() -> bool:
    try:
        from huggingface_hub import constants

        if getattr(constants, "HF_HUB_OFFLINE", False):
            return True
    except Exception:  # noqa: BLE001
        pass
    return os.environ.get("HF_HUB_OFFLINE", "").upper() in ("1", "ON", "YES", "TRUE")


def _kind(errors: list[BaseException]) -> tuple[str, BaseException] | None:
    """What a chain of exceptions says of a hub model: gated, missing, offline or invalid."""
    for kind, names in (("gated", {"GatedRepoError"}), ("missing", {"RepositoryNotFoundError"}),
                        ("offline", {"OfflineModeIsEnabled", "LocalEntryNotFoundError"} | _NETWORK_ERRORS),
                        ("invalid", {"HFValidationError"})):
        for e in errors:
            if _names(e) & names:
                return kind, e
    for e in errors:  # a bare HTTP error of the hub: 401/403 is no access, 404 no such repository
        names = _names(e)
        status = getattr(getattr(e, "response", None), "status_code", None)
        if "HfHubHTTPError" not in names or "EntryNotFoundError" in names:  # a file the repo lacks: not these
            continue
        if status in (401, 403):
            return "gated", e
        if status == 404:
            return "missing", e
    for e in errors:
        if isinstance(e, (ConnectionError, TimeoutError)):
            return "offline", e
    return None


def _hub_message(argument: str, repo_id: str, kind: str, error: BaseException, example: str = "namespace/name") -> str:
    if kind == "offline":
        why = "HF_HUB_OFFLINE is set" if _offline() or "OfflineModeIsEnabled" in _names(error) else \
            _first_line(next((e for e in reversed(_chain(error)) if _names(e) & _NETWORK_ERRORS), error))
        return (f"{argument} {repo_id} is not a local folder nor in the local Hugging Face cache, and the hub cannot "
                f"be reached ({why}): {fix(repo_id)}")
    if kind == "gated":
        return (f"{argument} {repo_id} is a gated repository on the Hugging Face hub and this machine has no access "
                f"(accept its terms on {HUB}/{repo_id} and log in, or set HF_TOKEN): {fix(repo_id)}")
    if kind == "missing":
        return (f"{argument} {repo_id} is not a local folder nor a repository on the Hugging Face hub (or a private "
                f"one this machine has no token for): check the id, or {fix(repo_id)}")
    return f"{argument} {repo_id} does not exist (a local checkpoint folder, or a hub id such as {example})"


def not_a_model_folder(argument: str, where, detail: str = "no config.json", example: str = "ID") -> UserError:
    return UserError(f"{argument} {where} is not a model folder ({detail}): download the model with "
                     f"'{download_command(example)}' and pass DIR, or pass a hub id")


def _probe(repo_id: str) -> None:
    """Ask the hub whether `repo_id` exists and this machine may read it; downloads nothing."""
    import huggingface_hub

    check = getattr(huggingface_hub, "auth_check", None)
    if check is not None:
        check(repo_id)
    else:  # huggingface_hub before auth_check
        huggingface_hub.HfApi().model_info(repo_id)


def load_error(argument: str, where, error: BaseException, local: os.PathLike | str | None = None,
               example: str = "ID") -> UserError | None:
    """The one-line `UserError` for an exception of loading the model `where` (what the user
    passed as `argument`; `local`: the folder it was loaded from, where that differs), or None
    when the exception is not about the model not being here (a bug keeps its traceback)."""
    from empire.storage import is_uri

    if isinstance(error, UserError):
        return error
    text = str(where)
    if is_uri(text) and local is None and isinstance(error, FileNotFoundError):  # empire.storage.local_copy's
        return UserError(f"{argument}: {error}")
    errors = _chain(error)
    found = _kind(errors)
    folder = Path(local if local is not None else text).expanduser()
    if found is not None and (found[0] != "invalid" or not folder.is_dir()):
        return UserError(_hub_message(argument, text, *found, example))
    if folder.is_dir():
        if isinstance(error, OSError) or (isinstance(error, ValueError) and not (folder / "config.json").exists()):
            detail = "no config.json" if not (folder / "config.json").exists() else _first_line(error)
            return not_a_model_folder(argument, text, detail, example)
        return None
    if is_hub_id(text) and isinstance(error, OSError):  # transformers' OSError that dropped the hub's reason
        try:
            _probe(text)
        except Exception as probe:  # noqa: BLE001 - classified below
            found = _kind(_chain(probe))
            if found is not None:
                return UserError(_hub_message(argument, text, *found, example))
        return UserError(f"{argument} {text} cannot be loaded from the Hugging Face hub ({_first_line(error)}): "
                         f"{fix(text)}")
    return None


@contextlib.contextmanager
def model_load(argument: str, where, local: os.PathLike | str | None = None, example: str = "ID"):
    """Around a model load: a model that is not here ends as one `UserError` (module docstring)."""
    try:
        yield
    except Exception as e:
        translated = load_error(argument, where, e, local, example)
        if translated is None or translated is e:
            raise
        raise translated from e


def check_model(argument: str, where, files: tuple[str, ...] = ("config.json",), example: str = "ID") -> None:
    """Before any work, in the driver: `where` (a folder, a URI or a hub id, what the user passed
    as `argument`) can be loaded here, else one `UserError` naming it and the fix. A hub id not in
    the local cache passes when the hub answers for it (the loaders download it then)."""
    from empire.storage import is_uri, local_copy, without_options

    text = str(where)
    if is_uri(text):  # copied to this node once; the loaders find the copy
        try:
            folder = local_copy(text)
        except FileNotFoundError as e:
            raise UserError(f"{argument}: {e}") from None
        except OSError as e:  # the store cannot be reached or read
            raise UserError(f"{argument} {without_options(text)} cannot be read ({_first_line(e)}): check the URI "
                            f"and the store's credentials, or pass a local folder") from None
        _check_folder(argument, text, folder, files, example)
        return
    path = Path(text).expanduser()
    if path.exists():
        _check_folder(argument, text, path, files, example)
        return
    if not is_hub_id(text):
        raise UserError(f"{argument} {text} does not exist (a local checkpoint folder, or a hub id such as {example})")
    try:
        from huggingface_hub import snapshot_download

        snapshot = Path(snapshot_download(text, local_files_only=True))
        if all((snapshot / f).exists() for f in files):
            return
    except Exception:  # noqa: BLE001 - not in the cache: ask the hub below
        pass
    try:
        _probe(text)
    except Exception as e:  # noqa: BLE001 - classified; anything else is said as it is
        found = _kind(_chain(e))
        raise UserError(_hub_message(argument, text, *found, example) if found else
                        f"{argument} {text} cannot be checked on the Hugging Face hub ({_first_line(e)}): "
                        f"{fix(text)}") from None
    logger.warning("%s %s is not in the local Hugging Face cache: each node downloads it from the hub", argument, text)


def _check_folder(argument: str, where: str, folder: Path, files: tuple[str, ...], example: str) -> None:
    missing = [f for f in files if not (folder / f).exists()] if folder.is_dir() else list(files)
    if missing:
        raise not_a_model_folder(argument, where, f"no {', '.join(missing)}" if folder.is_dir() else "a file",
                                 example)
