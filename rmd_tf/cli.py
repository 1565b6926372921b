"""What every command-line entry point shares: absl's app, and clean errors for bad input."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

from absl import app

from rmd_tf.errors import RmdError

BAD_INPUT_EXIT = 2


def reports_errors(main: Callable) -> Callable:
    """Wraps an absl main: a project error (bad file, bad argument) prints one line and exits 2."""

    @functools.wraps(main)
    def wrapped(argv):
        try:
            return main(argv)
        except RmdError as error:
            print(f"error: {error}", file=sys.stderr)
            return BAD_INPUT_EXIT

    return wrapped


def run_app(main: Callable, define_flags: Callable[[], None]) -> None:
    """Defines the app's flags, then runs `main` under absl with `reports_errors`."""
    define_flags()
    app.run(reports_errors(main))
