"""The preamble every job shares: its command line (`--config` and `key=value` overrides), its
logging, its config, and Ray's start-up. A job keeps its own arguments and its own work.

    parser = job_parser(__doc__)
    parser.add_argument("--dataset", ...)
    args = parser.parse_args(argv)
    cfg = job_config(args)

(Each script under `jobs/` still puts the checkout on `sys.path` itself, before it can import
this module.)
"""

from __future__ import annotations

import argparse
import logging

from empire.config import EmpireConfig, load_config

LOG_FORMAT = "%(asctime)s %(name)s %(message)s"


def add_config_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--config", default="tiny", help="preset name (tiny, paper) or YAML path")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides (docs/CONFIG.md)")
    return parser


def job_parser(doc: str | None, config: bool = True) -> argparse.ArgumentParser:
    """A job's parser, described by the first paragraph of its docstring, with `--config` and
    overrides unless `config` is false (the parser's subcommands then add them)."""
    parser = argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])
    return add_config_arguments(parser) if config else parser


def job_config(args: argparse.Namespace, extra: list[str] | None = None) -> EmpireConfig:
    """Logging set up, then the resolved config of `--config` with the overrides (and `extra`)."""
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    return load_config(args.config, [*args.overrides, *(extra or [])])


def start_ray(log_to_driver: bool = False, progress_bars: bool = False) -> None:
    """Connect to the cluster (`ray job submit`, RAY_ADDRESS) or start a local one; Ray Data's
    progress bars off unless asked for, so a job's log stays readable."""
    import ray

    if not ray.is_initialized():
        ray.init(log_to_driver=log_to_driver)
    ray.data.DataContext.get_current().enable_progress_bars = progress_bars
