"""The `lumos` binary as a Unix tool: a reader that goes away (`lumos tasks | head -1`)
ends it quietly, never with a panic trace."""

from __future__ import annotations

import signal
import subprocess

from _helpers import BIN, ROOT


def test_a_closed_stdout_ends_lumos_quietly():
    # The read end is closed before lumos writes anything, so its first write meets a pipe
    # without a reader. Rust's default (SIGPIPE ignored) made println! panic here.
    proc = subprocess.Popen([str(BIN), "tasks"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGPIPE, (proc.returncode, err)
    assert b"panicked" not in err and err.strip() == b"", err
