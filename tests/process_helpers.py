"""Child processes stopped the way a user stops them (Ctrl-C, SIGTERM), for the stop tests."""

from __future__ import annotations

import signal
import subprocess


def stop_once_ready(command: list[str], ready: str, signal_name: str, timeout: float) -> subprocess.CompletedProcess:
    """Starts `command`, sends it `signal_name` once a stdout line starts with `ready`, and waits for it."""
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in child.stdout:
        if line.startswith(ready):
            break
    child.send_signal(getattr(signal, signal_name))
    stdout, stderr = child.communicate(timeout=timeout)
    return subprocess.CompletedProcess(command, child.returncode, stdout, stderr)
