"""What every command-line entry point shares: absl's app, `--help`, and clean errors.

The convention of every tool (docs/troubleshooting.md, "Errors and exit statuses"):

* `--help` prints what the tool does, examples and the tool's own flags with their defaults, and
  exits 0 without importing TensorFlow; `--helpfull` adds absl's own flags.
* A bad flag value, a stray argument or a project error (bad file, bad argument) prints one line
  `error: ...` and exits 2, the "bad input" status; absl's own parser would exit 1. So does an
  operating-system error about a named file (a folder that is a file, no permission).
* Ctrl-C (SIGINT) prints one line and exits 1, like a stop by SIGTERM; tools that keep state
  (`rmd-train`, `rmd-evaluate`, `rmd-demo`) first save it (`stop_signals`).
* Any other exception is a bug or an environment problem: one line names it and the log file
  that holds the traceback (under `$RMD_TF_LOG_DIR`, default <temp>/rmd_tf_logs), exit 4.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
import tempfile
import textwrap
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

from absl import app, flags

from rmd_tf.errors import RmdError

DONE_EXIT = 0
STOPPED_EXIT = 1
BAD_INPUT_EXIT = 2
UNEXPECTED_EXIT = 4
HELP_ARGS = ("--help", "-help", "-h", "-?", "--helpshort", "-helpshort")
FULL_HELP_ARGS = ("--helpfull", "-helpfull")
LOG_DIR_VARIABLE = "RMD_TF_LOG_DIR"
_HELP_WIDTH = 100
# The flags the running tool defined (`run_app`), e.g. for handing them to worker processes.
defined_flags: list[str] = []


class Stopped(BaseException):  # noqa: N818  (a stop, not an error)
    """Raised by `stop_signals` when SIGTERM or SIGINT arrives; the tool saves its state and exits 1.

    A BaseException, as KeyboardInterrupt: an `except Exception` on the way must not swallow it.
    """

    def __init__(self, signal_name: str):
        super().__init__(signal_name)
        self.signal_name = signal_name


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """Within the block, SIGTERM and SIGINT raise `Stopped` where the program is.

    The tool catches it, writes its partial state atomically and exits 1. A second Ctrl-C kills
    the process at once (the last state written stays whole); a second SIGTERM is ignored, so the
    save the first one asked for completes. The previous handlers come back after the block.
    """

    def handler(signum, frame):
        del frame
        signal.signal(signum, signal.SIG_DFL if signum == signal.SIGINT else signal.SIG_IGN)
        raise Stopped(signal.Signals(signum).name)

    previous = {number: signal.signal(number, handler) for number in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for number, old in previous.items():
            signal.signal(number, old)


def tool_name() -> str:
    """The name the tool was started as: `rmd-train`, or `python -m rmd_tf.train.main`."""
    name = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "rmd_tf"
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if name.endswith(".py") and spec is not None:
        return f"python -m {spec.name.removesuffix('.__main__')}"  # a package's __main__: its name
    return name


def write_traceback_log(error: BaseException) -> Path | None:
    """Writes the command line and `error`'s traceback to a new log file; None if that fails."""
    folder = Path(os.environ.get(LOG_DIR_VARIABLE) or Path(tempfile.gettempdir()) / "rmd_tf_logs")
    path = folder / f"{tool_name().rpartition(' ')[2]}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with path.open("w", encoding="utf-8") as log:
            log.write("command: " + " ".join(sys.argv) + "\n")
            log.write("working directory: " + os.getcwd() + "\n\n")
            log.write("".join(traceback.format_exception(type(error), error, error.__traceback__)))
    except OSError:
        return None
    return path


def one_line(error: BaseException, limit: int = 500) -> str:
    """`error`'s message on one line, at most `limit` characters (TensorFlow's can span pages)."""
    text = " ".join(str(error).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def reports_errors(main: Callable) -> Callable:
    """Wraps an absl main with the convention above (one line for every way it can end badly)."""

    @functools.wraps(main)
    def wrapped(argv):
        try:
            if len(argv) > 1:  # no tool takes positional arguments: every input is a flag
                raise app.UsageError(f"unexpected arguments {argv[1:]}: every input is a --flag (--help lists them)")
            return main(argv)
        except (RmdError, flags.Error, app.UsageError) as error:
            print(f"error: {error}", file=sys.stderr)
            return BAD_INPUT_EXIT
        except OSError as error:
            if error.filename is None:
                return _unexpected(error)
            print(f"error: {error.filename}: {error.strerror or error}", file=sys.stderr)
            return BAD_INPUT_EXIT
        except (KeyboardInterrupt, Stopped) as error:
            how = error.signal_name if isinstance(error, Stopped) else "SIGINT"
            print(f"stopped by {how}; work finished so far is kept: rerun the same command to go on",
                  file=sys.stderr)
            return STOPPED_EXIT
        except Exception as error:  # noqa: BLE001  (the last resort: a line and a log, not a traceback)
            return _unexpected(error)

    return wrapped


def _unexpected(error: BaseException) -> int:
    log = write_traceback_log(error)
    if log is None:
        traceback.print_exception(type(error), error, error.__traceback__)
        where = "the traceback is above (no log file could be written)"
    else:
        where = f"the traceback is in {log}"
    print(f"error: unexpected {type(error).__name__}: {one_line(error)}; {where}. "
          "Please report it with that file.", file=sys.stderr)
    return UNEXPECTED_EXIT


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
    except UnicodeDecodeError as error:  # absl reads a --flagfile as UTF-8 text
        given = [a.split("=", 1)[1] for a in argv if a.startswith(("--flagfile=", "-flagfile="))]
        print(f"error: {', '.join(given) or '--flagfile'}: a flag file that is not UTF-8 text (byte {error.start}: "
              f"{error.reason})", file=sys.stderr)
        sys.exit(BAD_INPUT_EXIT)


def own_flags_help(flag_values: flags.FlagValues, names: list[str]) -> str:
    """The help of the flags `names`: `--name` (or `--[no]name`), its help and its default."""
    lines = []
    for name in names:
        flag = flag_values[name]
        shown = f"--[no]{name}" if flag.boolean else f"--{name}"
        lines.append(f"  {shown}  (default: {_shown_default(flag_values, name)})")
        lines.extend(textwrap.wrap(flag.help, _HELP_WIDTH, initial_indent="      ", subsequent_indent="      "))
    return "\n".join(lines)


def _shown_default(flag_values: flags.FlagValues, name: str) -> str:
    default = flag_values[name].default
    if default is None:
        return "none, required" if _required(flag_values, name) else "none"
    if isinstance(default, bool):
        return str(default).lower()
    if isinstance(default, (list, tuple)):
        return ",".join(map(str, default)) or "empty"
    return str(default) if default != "" else "empty"


def _required(flag_values: flags.FlagValues, name: str) -> bool:
    return any(getattr(v, "flag_name", None) == name and "must have a value other than None" in v.message
               for v in flag_values[name].validators)


def print_help(doc: str | None, flag_values: flags.FlagValues, own: list[str], full: bool) -> None:
    """The tool's `--help` (or `--helpfull`) on stdout."""
    text = textwrap.dedent(doc or "").strip()
    print(text or tool_name())
    print(f"\nFlags of {tool_name()} (also read from --flagfile=FILE, one --flag=value per line):")
    print(own_flags_help(flag_values, own))
    if full:
        print("\nEvery flag, by module:\n")
        print(flag_values.get_help())
    else:
        print("\n--helpfull also lists absl's own flags (logging, --flagfile).")
    if "Exit status" in text:
        return
    status = (f"Exit status: {DONE_EXIT} done; {STOPPED_EXIT} finished with something skipped or failed, or "
              f"stopped (SIGTERM, Ctrl-C: rerun to go on); {BAD_INPUT_EXIT} bad input, nothing done; "
              f"{UNEXPECTED_EXIT} unexpected error (the traceback is in the log file named).")
    print("\n" + textwrap.fill(status, _HELP_WIDTH))


def _unknown_flags(arguments: list[str], flag_values: flags.FlagValues) -> list[str]:
    names = [a[2:].split("=", 1)[0] for a in arguments if a.startswith("--") and len(a) > 2]
    return [n for n in names if n not in flag_values and not (n.startswith("no") and n[2:] in flag_values)]


def run_app(main: Callable, define_flags: Callable[[], None], flag_values: flags.FlagValues = flags.FLAGS,
            passthrough: Callable[[list[str]], list[str]] | None = None) -> None:
    """Defines the app's flags, answers `--help`, then runs `main` under absl with the convention above.

    Args:
        passthrough: takes argv, keeps the arguments meant for another parser (Beam's pipeline
            options) and returns the rest; called only when argv holds flags the app does not define.
    """
    before = set(flag_values)
    define_flags()
    own = [name for name in flag_values if name not in before and flag_values[name].name == name]
    defined_flags[:] = own
    arguments = sys.argv[1:]
    if "--" in arguments:
        arguments = arguments[: arguments.index("--")]
    wants_full = any(a in FULL_HELP_ARGS for a in arguments)
    if wants_full or any(a in HELP_ARGS for a in arguments):
        print_help(sys.modules[main.__module__].__doc__, flag_values, own, wants_full)
        sys.exit(DONE_EXIT)
    if passthrough is not None and _unknown_flags(arguments, flag_values):
        sys.argv = passthrough(sys.argv)
    app.run(reports_errors(main), flags_parser=lambda argv: parse_flags(argv, flag_values))
