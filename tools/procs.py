"""Child processes of a run, each in its own process group, all stopped on every way out.

:class:`ProcessGroup` is a context manager. Children started with :meth:`ProcessGroup.start` run
in a new session (their own process group, so a terminal's Ctrl-C reaches only the orchestrator,
which then stops them in order) and, on Linux, get SIGTERM if the orchestrator dies
(``PR_SET_PDEATHSIG``). Their stdout and stderr are read by threads into line lists; stderr can be
echoed live with a ``[name]`` prefix.

Leaving the ``with`` block by any path - normal end, exception, KeyboardInterrupt (SIGINT),
SIGTERM to the orchestrator (turned into ``KeyboardInterrupt`` while the block runs in the main
thread), or :class:`ProcTimeout` from :meth:`ProcessGroup.wait` - stops every child still running:
SIGTERM to its whole process group, then SIGKILL after ``grace_s``. A process group whose leader
already exited is still signalled, so grandchildren do not survive either.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import IO, Sequence

__all__ = ["Proc", "ProcessGroup", "ProcTimeout"]


class ProcTimeout(Exception):
    """A wall-clock timeout expired while waiting for children (they are stopped)."""

    def __init__(self, names: Sequence[str], timeout_s: float) -> None:
        self.names = list(names)
        self.timeout_s = timeout_s
        super().__init__(f"timeout after {timeout_s:g} s waiting for {', '.join(names)}")


def set_pdeathsig(sig: int = signal.SIGTERM) -> None:  # runs in the child between fork and exec
    """``prctl(PR_SET_PDEATHSIG, sig)``: the child gets ``sig`` when its parent dies. prctl(2): the
    signal comes when the parent *thread* that forked the child exits. When a parent with threads is
    killed (SIGKILL of ``twip run``), its threads exit one by one: the first signal can come while
    other threads of the parent still live (``getppid()`` still names the parent), and another when
    the child is handed on to init. A child's handler must take a second one (a default handler put
    back after the first kills it), and must not read the parent's death from ``getppid()``."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(sig), 0, 0, 0)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - best effort (non-Linux)
        pass


@dataclass
class Proc:
    name: str
    argv: list
    popen: subprocess.Popen
    t_start: float
    t_end: float | None = None
    stdout_lines: list = field(default_factory=list)
    stderr_lines: list = field(default_factory=list)
    stopped_by_us: bool = False  # we had to signal it (it did not exit by itself)
    killed: bool = False  # SIGKILL was needed
    _threads: list = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    def running(self) -> bool:
        return self.popen.poll() is None

    @property
    def wall_s(self) -> float | None:
        return None if self.t_end is None else self.t_end - self.t_start

    @property
    def stdout(self) -> str:
        return "".join(self.stdout_lines)

    @property
    def stderr(self) -> str:
        return "".join(self.stderr_lines)

    def failed(self) -> bool:
        rc = self.popen.poll()
        return rc is None or rc != 0


def _reader(stream: IO[str], sink: list, echo: IO[str] | None, prefix: str) -> None:
    try:
        for line in iter(stream.readline, ""):
            sink.append(line)
            if echo is not None:
                try:
                    echo.write(prefix + line)
                    echo.flush()
                except (OSError, ValueError):
                    pass
    except (OSError, ValueError):
        pass
    finally:
        try:
            stream.close()
        except OSError:
            pass


class ProcessGroup:
    """Start, watch and always stop a set of child processes (see the module docstring)."""

    def __init__(self, grace_s: float = 3.0, echo_stderr: IO[str] | None = None, handle_sigterm: bool = True) -> None:
        self.grace_s = grace_s
        self.echo_stderr = echo_stderr
        self.handle_sigterm = handle_sigterm
        self.procs: dict[str, Proc] = {}
        self._old_term = None

    # -- context management ---------------------------------------------------------------------
    def __enter__(self) -> "ProcessGroup":
        if self.handle_sigterm and threading.current_thread() is threading.main_thread():

            def on_term(signum, frame):  # noqa: ARG001
                raise KeyboardInterrupt(f"signal {signum}")

            try:
                self._old_term = signal.signal(signal.SIGTERM, on_term)
            except (ValueError, OSError):
                self._old_term = None
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop_all()
        finally:
            if self._old_term is not None:
                signal.signal(signal.SIGTERM, self._old_term)
                self._old_term = None

    # -- starting -------------------------------------------------------------------------------
    def start(
        self, name: str, argv: Sequence[str], env: dict | None = None, cwd: str | None = None, echo: bool | None = None
    ) -> Proc:
        if name in self.procs:
            raise ValueError(f"process name {name!r} already used")
        full_env = None
        if env is not None:
            full_env = dict(os.environ)
            full_env.update(env)
        popen = subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env=full_env,
            cwd=cwd,
            start_new_session=True,
            preexec_fn=set_pdeathsig if sys.platform.startswith("linux") else None,
        )
        p = Proc(name, list(argv), popen, time.monotonic())
        self.procs[name] = p
        echo_to = self.echo_stderr if echo is None or echo else None
        for stream, sink, out in ((popen.stdout, p.stdout_lines, None), (popen.stderr, p.stderr_lines, echo_to)):
            th = threading.Thread(
                target=_reader, args=(stream, sink, out, f"[{name}] "), name=f"procs-{name}", daemon=True
            )
            th.start()
            p._threads.append(th)
        waiter = threading.Thread(target=self._wait_end, args=(p,), name=f"procs-wait-{name}", daemon=True)
        waiter.start()
        p._threads.append(waiter)
        return p

    @staticmethod
    def _wait_end(p: Proc) -> None:
        p.popen.wait()
        p.t_end = time.monotonic()

    # -- waiting --------------------------------------------------------------------------------
    def wait(
        self, names: Sequence[str] | str | None = None, timeout: float | None = None, raise_on_timeout: bool = True
    ) -> bool:
        """Wait until the named children (default: all) have exited. On timeout: stop them all
        and raise :class:`ProcTimeout` (or return False with ``raise_on_timeout=False``)."""
        if isinstance(names, str):
            names = [names]
        procs = [self.procs[n] for n in (names or list(self.procs))]
        deadline = None if timeout is None else time.monotonic() + timeout
        for p in procs:
            while True:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                try:
                    # short slices keep the main thread responsive to SIGINT / SIGTERM
                    p.popen.wait(timeout=0.2 if left is None else min(0.2, left))
                    break
                except subprocess.TimeoutExpired:
                    continue
        late = [p.name for p in procs if p.running()]
        if late:
            if raise_on_timeout:
                self.stop_all()
                raise ProcTimeout(late, timeout or 0.0)
            return False
        self._join_readers(procs)
        return True

    def wait_line(self, name: str, prefix: str, timeout: float) -> str | None:
        """Wait until child ``name`` prints a stdout line starting with ``prefix``; the line, or
        None if the child exited first or ``timeout`` (s) passed. The child keeps running."""
        p = self.procs[name]
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            lines = p.stdout_lines
            for line in lines[seen:]:
                if line.startswith(prefix):
                    return line
            seen = len(lines)
            if not p.running():
                time.sleep(0.05)  # the reader thread's last lines
                return next((ln for ln in p.stdout_lines[seen:] if ln.startswith(prefix)), None)
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.01)

    def _join_readers(self, procs) -> None:
        for p in procs:
            if p.t_end is None:
                p.t_end = time.monotonic()
            for th in p._threads:
                th.join(timeout=1.0)

    # -- stopping -------------------------------------------------------------------------------
    @staticmethod
    def _signal_group(p: Proc, sig: int) -> None:
        try:
            os.killpg(p.pid, sig)  # start_new_session: pgid == pid
        except (ProcessLookupError, PermissionError):
            pass

    @staticmethod
    def _group_alive(p: Proc) -> bool:
        try:
            os.killpg(p.pid, 0)
            return True
        except (ProcessLookupError, PermissionError):
            return False

    def stop(self, name: str, grace_s: float | None = None) -> None:
        self._stop([self.procs[name]], self.grace_s if grace_s is None else grace_s)

    def stop_all(self, grace_s: float | None = None) -> None:
        """SIGTERM every child's process group, SIGKILL what is left after the grace period."""
        self._stop(list(self.procs.values()), self.grace_s if grace_s is None else grace_s)

    def _stop(self, procs: list, grace: float) -> None:
        for p in procs:
            if p.running():
                p.stopped_by_us = True
            self._signal_group(p, signal.SIGTERM)  # also reaches leftovers of an exited leader
        deadline = time.monotonic() + grace
        for p in procs:
            left = max(0.0, deadline - time.monotonic())
            try:
                p.popen.wait(timeout=left)
            except subprocess.TimeoutExpired:
                pass
        for p in procs:
            if p.running():
                p.killed = True
                self._signal_group(p, signal.SIGKILL)
            elif self._group_alive(p):  # leftovers of an exited leader that ignored SIGTERM
                self._signal_group(p, signal.SIGKILL)
        for p in procs:
            try:
                p.popen.wait(timeout=5.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL does not fail
                pass
        self._join_readers(procs)
