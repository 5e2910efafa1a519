"""Fixtures of the firmware-tools tests: the virtual King Spider (real dynamixel_sdk on the
emulated bus's pty), the command run in-process, and the command run on a pseudo-terminal as a
user at a terminal would run it."""
from __future__ import annotations

import contextlib
import json
import os
import pty
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_tools.cli import main
from sim.bioloid.server import VirtualBioloid


@pytest.fixture
def vb():
    with VirtualBioloid("king-spider", clock="realtime") as robot:
        yield robot


def runner(port: str, capsys, *options: str):
    """``run(command, *args, json_out=False)`` → (exit code, stdout or its JSON, stderr): the
    command in-process on ``port``, with ``options`` (e.g. ``--link cm5``) after the command."""
    def run(*argv, json_out=False):
        args = [argv[0], "--port", port, *options, *argv[1:]] + (["--json"] if json_out else [])
        code = main(args)
        cap = capsys.readouterr()
        return code, (json.loads(cap.out) if json_out and cap.out.strip() else cap.out), cap.err
    return run


@pytest.fixture
def cli(vb, capsys):
    """``cli(command, *args, json_out=False)`` → (exit code, stdout or its JSON, stderr), on vb's port."""
    return runner(vb.port, capsys)


def torque_all_off(robot: VirtualBioloid) -> bool:
    return all(robot.world.tables[i].value("torque_enable") == 0 for i in robot.world.robot.servo_ids)


@pytest.fixture
def no_torque(vb):
    """``no_torque()``: True when every servo of vb has its torque off."""
    return lambda: torque_all_off(vb)


class PtySession:
    """``firmware-tools ARGS`` in a child process whose stdin, stdout and stderr are a pty (stdout
    a file instead when ``stdout`` names one: to read --json output apart from the prompts)."""

    def __init__(self, argv: list[str], timeout: float = 60.0, stdout: Path | None = None) -> None:
        self.master, slave = pty.openpty()
        # A child inherits an ignored SIGINT (a suite started in the background, `nohup … &`), and
        # Python then keeps ignoring it; a handler, unlike SIG_IGN, is reset to the default by exec,
        # so the child gets Ctrl-C as it would from a terminal.
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            with open(stdout, "wb") if stdout else contextlib.nullcontext(slave) as out:
                # -X faulthandler: a child that hangs is sent SIGABRT by wait(), and prints its stacks
                self.proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "firmware_tools.cli",
                                              *argv], stdin=slave, stdout=out, stderr=slave, close_fds=True)
        finally:
            signal.signal(signal.SIGINT, previous)
        os.close(slave)
        self.seen, self.pos, self.timeout = b"", 0, timeout

    @property
    def text(self) -> str:
        return self.seen.decode(errors="replace")

    def _read(self, wait: float) -> bool:
        """Read what is there within ``wait`` s; False at the end of output."""
        ready, _, _ = select.select([self.master], [], [], wait)
        if not ready:
            return True
        try:
            chunk = os.read(self.master, 4096)
        except OSError:  # EIO: the child closed its side
            return False
        self.seen += chunk
        return bool(chunk)

    def expect(self, pattern: str, *, or_end: bool = False) -> re.Match | None:
        """Wait for ``pattern`` (a regex) in the output after the previous match; with ``or_end``,
        None when the output ends without it."""
        regex = re.compile(pattern.encode())
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            match = regex.search(self.seen, self.pos)
            if match:
                self.pos = match.end()
                return match
            if not self._read(0.2) and not regex.search(self.seen, self.pos):
                if or_end:
                    return None
                break
        raise AssertionError(f"{pattern!r} not seen; the session so far:\n{self.text}")

    def send(self, text: str) -> None:
        os.write(self.master, text.encode())

    def answer(self, *dialogue: str) -> None:
        """Pairs of (pattern to wait for, line to type): the Enter is added."""
        for pattern, line in zip(dialogue[::2], dialogue[1::2]):
            self.expect(pattern)
            self.send(line + "\n")

    def wait(self) -> int:
        """Read to the end of the output; the exit code. A child still running after the
        timeout is sent SIGABRT, and the failure shows the stacks it printed."""
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline and self._read(0.2):
            if self.proc.poll() is not None and not select.select([self.master], [], [], 0)[0]:
                break
        try:
            return self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGABRT)
            end = time.monotonic() + 5
            while time.monotonic() < end and self._read(0.2):
                pass
            raise AssertionError(f"the command had not exited {self.timeout + 10:g} s on; its output and "
                                 f"stacks:\n{self.text}") from None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        os.close(self.master)


@pytest.fixture
def spawn(vb):
    """``spawn(command, *args)`` → a PtySession of the command on vb's port; killed at the end."""
    sessions: list[PtySession] = []

    def start(*argv: str, stdout: Path | None = None) -> PtySession:
        sessions.append(PtySession([argv[0], "--port", vb.port, *argv[1:]], stdout=stdout))
        return sessions[-1]

    yield start
    for session in sessions:
        session.close()
