"""A policy out of the rig's process: `vtam serve-policy` as a child, and its client.

The app's Evaluate view and `vtam eval --checkpoint` both run the policy this way, so torch stays out of the
process that runs the rig's devices, control loop and recorder (the model's inference threads no longer compete
with them for the GIL, and a policy that crashes or runs out of memory takes only its own process down).

The child serves one checkpoint on a loopback port of its choosing and prints where; the parent connects to it
with `RemotePolicy`. It runs in its own process group (a Ctrl-C meant for the parent is not its) and ends when
the parent stops it, or when the parent goes away (its standard input closes).
"""

from __future__ import annotations

import collections
import contextlib
import os
import queue
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO

from train.policy import TOKEN_ENV, RemotePolicy

SERVER = (sys.executable, "-m", "vtam", "serve-policy")
SERVING_RE = re.compile(r"serving (\S+) at (wss?://\S+)")


class PolicyError(RuntimeError):
    """The policy could not be loaded or reached; the message says why and what to do."""


class PolicyProcess:
    """`vtam serve-policy` for one checkpoint in a child process (its own process group), and its client.

    `start` waits (at most `timeout_s`) for the child's "serving ... at ws://..." line and connects; when the
    child fails, the error carries the end of its stderr. `stop` ends the child by its pid: SIGTERM, then
    SIGKILL if it is still there after a timeout.
    """

    def __init__(
        self,
        checkpoint: Path,
        *,
        device: str = "cpu",
        denoise_steps: int | None = None,
        noise: float | None = None,
        timeout_s: float = 180.0,
        command: Sequence[str] = SERVER,
        lerobot: bool = False,
    ) -> None:
        self.checkpoint = Path(checkpoint)
        self.lerobot = lerobot  # `checkpoint` is a policy saved by lerobot (serve-policy --lerobot-policy)
        self.device = device
        self.denoise_steps = denoise_steps  # the action expert's steps per chunk (None: the server's default)
        self.noise = noise  # the scale of its sampler's starting noise (None: the server's default)
        self.timeout_s = timeout_s
        self.command = tuple(command)
        self.url: str | None = None
        self.policy: RemotePolicy | None = None
        self._proc: subprocess.Popen[str] | None = None
        self._output: collections.deque[str] = collections.deque(maxlen=40)  # its last lines, both streams
        self._readers: list[threading.Thread] = []
        self._stopping = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def returncode(self) -> int | None:
        """The child's exit code once it has ended (None while it runs or before it started)."""
        return self._proc.poll() if self._proc is not None else None

    def start(self, progress: Callable[[str], None] = lambda _text: None) -> RemotePolicy:
        """Start the child, wait for it to serve, connect. `progress` hears how long it has been loading."""
        flag = "--lerobot-policy" if self.lerobot else "--checkpoint"
        argv = [*self.command, flag, str(self.checkpoint), "--port", "0", "--device", self.device]
        if self.denoise_steps is not None and not self.lerobot:
            argv += ["--denoise-steps", str(self.denoise_steps)]
        if self.noise is not None and not self.lerobot:
            argv += ["--noise", str(self.noise)]
        argv.append("--exit-with-stdin")  # the pipe closes when the parent ends, however it ends
        try:
            self._proc = proc = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                bufsize=1,
                # on loopback it needs no access token, and this client sends none
                env={**{k: v for k, v in os.environ.items() if k != TOKEN_ENV}, "PYTHONUNBUFFERED": "1"},
                start_new_session=True,  # its own process group: a Ctrl-C meant for the parent is not its
            )
        except OSError as e:
            raise PolicyError(f"cannot load the policy: cannot start {argv[0]}: {e}") from e
        served: queue.Queue[str] = queue.Queue()
        assert proc.stdout is not None and proc.stderr is not None
        for stream, found in ((proc.stdout, served), (proc.stderr, None)):
            reader = threading.Thread(
                target=self._read, args=(stream, found), name=f"policy-{proc.pid}", daemon=True
            )
            reader.start()
            self._readers.append(reader)
        t0 = time.monotonic()
        while True:
            try:
                self.url = served.get(timeout=0.5)
                break
            except queue.Empty:
                pass
            code = proc.poll()
            if code is not None:
                for reader in self._readers:
                    reader.join(timeout=2.0)  # the last words of its stderr
                if self._stopping:
                    raise PolicyError("cancelled: the policy was unloaded while it loaded")
                raise PolicyError(
                    f"cannot load the policy: `vtam serve-policy` exited (code {code}): {self.tail()}"
                )
            waited = time.monotonic() - t0
            if waited > self.timeout_s:
                self.stop()
                raise PolicyError(
                    f"cannot load the policy: `vtam serve-policy` did not serve within {self.timeout_s:g} s; "
                    f"its last output: {self.tail() or '(nothing)'}"
                )
            progress(f"starting the policy server (pid {proc.pid}): {waited:.0f} s")
        try:
            self.policy = RemotePolicy(self.url)
        except (ConnectionError, RuntimeError, OSError) as e:
            self.stop()
            raise PolicyError(f"cannot load the policy: {e}") from e
        return self.policy

    def _read(self, stream: IO[str], served: queue.Queue[str] | None) -> None:
        for line in stream:
            line = line.rstrip()
            if not line:
                continue
            match = SERVING_RE.search(line) if served is not None else None
            if match is not None and served is not None:
                served.put(match.group(2))
            else:
                self._output.append(line)

    def tail(self) -> str:
        """What the child last said: its error line (`error: ...`, or a traceback's closing exception line)."""
        output = list(self._output)
        unindented = [line for line in output if not line[:1].isspace()]
        return (unindented or output or [""])[-1]

    def stop(self, *, timeout_s: float = 10.0) -> int | None:
        """Close the client, end the child (SIGTERM, SIGKILL after `timeout_s`); returns its exit code."""
        self._stopping = True
        if self.policy is not None:
            with contextlib.suppress(Exception):
                self.policy.close()
            self.policy = None
        proc = self._proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10.0)
        for reader in self._readers:
            reader.join(timeout=2.0)
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        return proc.returncode
