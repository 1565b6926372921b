"""The command-line convention of every tool: bad input is one `error:` line and exit 2."""

from __future__ import annotations

import subprocess
import sys

import pytest
from absl import app, flags

from rmd_tf.cli import BAD_INPUT_EXIT, parse_flags, reports_errors
from rmd_tf.errors import FormatError


def test_a_bad_flag_value_is_one_line_and_exit_2(capsys):
    values = flags.FlagValues()
    flags.DEFINE_integer("steps", 1, "Steps.", lower_bound=1, flag_values=values)
    assert parse_flags(["tool", "--steps=3", "left"], values) == ["tool", "left"]
    with pytest.raises(SystemExit) as stopped:
        parse_flags(["tool", "--steps=0"], values)
    assert stopped.value.code == BAD_INPUT_EXIT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--steps" in lines[0]
    with pytest.raises(SystemExit):
        parse_flags(["tool", "--no_such_flag=1"], values)
    assert "no_such_flag" in capsys.readouterr().err


@pytest.mark.parametrize("error", [FormatError("a.json: missing"), flags.Error("unexpected arguments: ['x']"),
                                   app.UsageError("unexpected arguments: x")])
def test_project_and_usage_errors_are_one_line_and_exit_2(error, capsys):
    def main(argv):
        raise error

    assert reports_errors(main)(["tool"]) == BAD_INPUT_EXIT
    assert capsys.readouterr().err == f"error: {error}\n"


def test_a_console_tool_refuses_a_bad_flag_with_exit_2_and_no_traceback():
    done = subprocess.run([sys.executable, "-m", "rmd_tf.data.validate_manifest", "--no_such_flag"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == BAD_INPUT_EXIT, done.stderr[-2000:]
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "no_such_flag" in errors[0] and "Traceback" not in done.stderr
