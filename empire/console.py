"""The `empire` command (pyproject.toml's [project.scripts]): `empire <subcommand> [arguments]`.

Each subcommand is a module with `main(argv)` (a job's own parser, its `user_errors` exit
status); adding one is one line in COMMANDS. The modules are imported only when their command
runs, so `empire --help` stays fast.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module with main(argv), one line of help)
COMMANDS = {
    "predict": ("empire.predict", "plan then act on your own image or video (docs/PREDICT.md)"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: empire <command> [arguments]   (empire <command> --help for its arguments)", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"empire: '{name}' is not a command ({', '.join(COMMANDS)}); see empire --help", file=sys.stderr)
        raise SystemExit(2)
    module = importlib.import_module(COMMANDS[name][0])
    sys.argv[0] = f"empire {name}"
    module.main(rest)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
