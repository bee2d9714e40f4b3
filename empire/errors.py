"""A user's mistakes end at once with one line naming the input and the fix (docs/ERRORS.md).

`UserError` is what a job raises for a missing path, a config that does not fit, a dataset in
the wrong state or resources the cluster lacks; `user_errors(job)` wraps a job's `main` so such
an error prints `job: message` on stderr and exits 2, without a traceback. Anything else is a
bug and keeps its traceback.
"""

from __future__ import annotations

import functools
import sys

from empire.config import ConfigError


class UserError(ValueError):
    """The inputs do not fit together; the message names them and the fix."""


def user_errors(job: str):
    def wrap(main):
        @functools.wraps(main)
        def run(*args, **kwargs):
            try:
                return main(*args, **kwargs)
            except (UserError, ConfigError) as e:
                print(f"{job}: {e}", file=sys.stderr)
                raise SystemExit(2) from None

        return run

    return wrap
