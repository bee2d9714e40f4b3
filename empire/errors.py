"""A user's mistakes end at once with one line naming the input and the fix (docs/ERRORS.md).

`UserError` is what a job raises for a missing path, a config that does not fit, a dataset in
the wrong state or resources the cluster lacks; `Unavailable`, for a service that does not
answer. `user_errors(job)` wraps a job's `main` so such an error prints `job: message` on stderr
and exits 2 (3 for `Unavailable`), without a traceback. Anything else is a bug and keeps its
traceback.
"""

from __future__ import annotations

import functools
import sys

from empire.config import ConfigError


class UserError(ValueError):
    """The inputs do not fit together; the message names them and the fix."""


class Unavailable(RuntimeError):
    """A service the job depends on (an annotation model server, say) could not be reached or
    kept failing past its retries: not the data's fault, so nothing is recorded against the
    data, and a rerun once the service answers resumes where the job stopped. Exit status 3."""


class Checks:
    """A job's checks before any work, every failure kept, so that one message names them all
    (one line each) rather than one per rerun:

        checks = Checks()
        with checks:
            check_base(...)
        with checks:
            require(...)
        checks.raise_any()
    """

    def __init__(self):
        self.errors: list[UserError] = []

    def __enter__(self):
        return self

    def __exit__(self, kind, error, tb) -> bool:
        if isinstance(error, UserError):
            self.errors.append(error)
            return True  # kept; the next check runs
        return False

    @property
    def failed(self) -> bool:
        return bool(self.errors)

    def raise_any(self) -> None:
        if len(self.errors) == 1:
            raise self.errors[0]
        if self.errors:
            raise UserError("\n".join(str(e) for e in self.errors))


def user_errors(job: str):
    def wrap(main):
        @functools.wraps(main)
        def run(*args, **kwargs):
            try:
                return main(*args, **kwargs)
            except (UserError, ConfigError) as e:  # one line per shortfall
                print("\n".join(f"{job}: {line}" for line in str(e).splitlines()), file=sys.stderr)
                raise SystemExit(2) from None
            except Unavailable as e:
                print(f"{job}: {e}", file=sys.stderr)
                raise SystemExit(3) from None

        return run

    return wrap
