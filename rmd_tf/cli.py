"""What every command-line entry point shares: absl's app, and clean errors for bad input.

A bad flag value, a stray argument or a project error (bad file, bad argument) prints one line
`error: ...` and exits 2, the README's "bad input" status; absl's own parser would exit 1.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

from absl import app, flags

from rmd_tf.errors import RmdError

BAD_INPUT_EXIT = 2


def reports_errors(main: Callable) -> Callable:
    """Wraps an absl main: a project or usage error prints one line and exits 2."""

    @functools.wraps(main)
    def wrapped(argv):
        try:
            return main(argv)
        except (RmdError, flags.Error, app.UsageError) as error:
            print(f"error: {error}", file=sys.stderr)
            return BAD_INPUT_EXIT

    return wrapped


def parse_flags(argv: list[str], flag_values: flags.FlagValues = flags.FLAGS) -> list[str]:
    """absl's flag parsing, but a bad flag is one line `error: ...` and exit 2.

    Returns:
        The arguments left after the flags (argv[0] first).
    """
    try:
        return flag_values(argv)
    except flags.Error as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(BAD_INPUT_EXIT)


def run_app(main: Callable, define_flags: Callable[[], None]) -> None:
    """Defines the app's flags, then runs `main` under absl with `parse_flags` and `reports_errors`."""
    define_flags()
    app.run(reports_errors(main), flags_parser=parse_flags)
