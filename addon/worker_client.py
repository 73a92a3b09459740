"""Client side of the worker protocol (docs/WORKER.md): start `python -m intercmdm_core.worker`, send
requests, and read events without ever blocking Blender.

Pure Python (no bpy, no torch). Two daemon threads drain the worker's stdout (parsed into an event
queue) and stderr (kept as the last lines, for error reports). When stdout closes, an ``exit`` event with
the return code is queued, so a worker that dies mid-run is noticed on the next poll.
"""
from __future__ import annotations

import collections
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

EXT_ROOT = Path(__file__).resolve().parent.parent   # holds intercmdm_core/
WORKER_MODULE = "intercmdm_core.worker"


class WorkerError(RuntimeError):
    """The worker could not be started or talked to."""


def worker_env(extra_paths=(), base_env=None) -> dict:
    """Environment for the worker: PYTHONPATH = extension root (+ dependency folders) first."""
    env = dict(os.environ if base_env is None else base_env)
    paths = [str(EXT_ROOT)] + [str(p) for p in extra_paths if p]
    old = env.get("PYTHONPATH")
    if old:
        paths.append(old)
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("PYTHONIOENCODING", "utf-8")
    # Blender sets these for its own Python; a different interpreter must not inherit them.
    env.pop("PYTHONHOME", None)
    return env


class WorkerClient:
    def __init__(self, python: str, *, extra_paths=(), args=(), env=None, stderr_lines: int = 60):
        self.python = str(python)
        self.extra_paths = list(extra_paths)
        self.args = list(args)
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.events: queue.Queue = queue.Queue()
        self.stderr_tail: collections.deque = collections.deque(maxlen=stderr_lines)
        self.noise: collections.deque = collections.deque(maxlen=20)   # non-JSON stdout lines
        self.returncode: int | None = None
        self._send_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._next_id = 0

    # -- life cycle -------------------------------------------------------------------------------
    def start(self) -> "WorkerClient":
        if not self.python:
            raise WorkerError("no Python interpreter is set")
        if not (os.path.isfile(self.python) and os.access(self.python, os.X_OK)):
            raise WorkerError(f"the Python interpreter {self.python!r} does not exist or is not executable")
        cmd = [self.python, "-u", "-m", WORKER_MODULE, *self.args]
        kwargs = {}
        if sys.platform == "win32":
            kwargs["creationflags"] = getattr(subprocess, "CREATE_NO_WINDOW", 0)
        else:
            kwargs["start_new_session"] = True       # Ctrl+C in Blender's terminal does not hit the worker
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, cwd=str(EXT_ROOT),
                                         env=worker_env(self.extra_paths, self.env), text=True,
                                         encoding="utf-8", errors="replace", bufsize=1, **kwargs)
        except OSError as exc:
            raise WorkerError(f"cannot start the worker with {self.python}: {exc}") from exc
        for target, name in ((self._read_stdout, "stdout"), (self._read_stderr, "stderr")):
            t = threading.Thread(target=target, name=f"intercmdm-worker-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 3.0) -> int | None:
        """Ask the worker to quit, then terminate, then kill; always reaps the process."""
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            try:
                self.send({"cmd": "quit"})
            except WorkerError:
                pass
            try:
                proc.stdin.close()
            except (OSError, ValueError):
                pass
            try:
                proc.wait(timeout=min(timeout, 1.0))
            except subprocess.TimeoutExpired:
                pass
        self.terminate(timeout)
        return self.returncode

    def terminate(self, timeout: float = 3.0) -> int | None:
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            try:
                proc.terminate()
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                try:
                    proc.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    pass
            except OSError:
                pass
        self.returncode = proc.poll()
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            try:
                if stream:
                    stream.close()
            except (OSError, ValueError):
                pass
        for t in self._threads:
            t.join(timeout=1.0)
        return self.returncode

    def kill(self) -> None:
        """Kill the worker hard (tests use it to simulate a crash)."""
        if self.alive():
            try:
                if sys.platform == "win32":
                    self.proc.kill()
                else:
                    os.kill(self.proc.pid, signal.SIGKILL)
            except OSError:
                pass

    # -- messages ---------------------------------------------------------------------------------
    def new_id(self, prefix: str = "r") -> str:
        self._next_id += 1
        return f"{prefix}{self._next_id}"

    def send(self, request: dict) -> None:
        if self.proc is None or self.proc.poll() is not None:
            raise WorkerError("the worker is not running")
        line = json.dumps(request, separators=(",", ":"))
        with self._send_lock:
            try:
                self.proc.stdin.write(line + "\n")
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError) as exc:
                raise WorkerError(f"the worker stopped reading requests: {exc}") from exc

    def poll(self, limit: int = 1000) -> list[dict]:
        """Every event received so far (at most `limit`), without waiting."""
        out = []
        while len(out) < limit:
            try:
                out.append(self.events.get_nowait())
            except queue.Empty:
                break
        return out

    def wait_event(self, timeout: float | None = None) -> dict | None:
        try:
            return self.events.get(timeout=timeout)
        except queue.Empty:
            return None

    def wait_for(self, kinds, timeout: float = 60.0) -> dict:
        """Block until an event of one of `kinds` (or `exit`) arrives; other events are dropped."""
        kinds = {kinds} if isinstance(kinds, str) else set(kinds)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise WorkerError(f"no {'/'.join(sorted(kinds))} event from the worker within {timeout:g} s")
            ev = self.wait_event(left)
            if ev is not None and (ev.get("event") in kinds or ev.get("event") == "exit"):
                return ev

    def stderr_text(self, lines: int = 12) -> str:
        tail = list(self.stderr_tail)[-lines:]
        return "\n".join(tail)

    # -- reader threads ---------------------------------------------------------------------------
    def _read_stdout(self) -> None:
        proc = self.proc
        try:
            for line in proc.stdout:
                line = line.strip()
                if not line:
                    continue
                try:
                    ev = json.loads(line)
                except ValueError:
                    self.noise.append(line)
                    continue
                if isinstance(ev, dict) and "event" in ev:
                    self.events.put(ev)
                else:
                    self.noise.append(line)
        except (OSError, ValueError):
            pass
        try:
            rc = proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            rc = proc.poll()
        self.returncode = rc
        # Let the stderr reader finish so the exit event can quote the last lines.
        for t in self._threads:
            if t is not threading.current_thread() and t.name.endswith("stderr"):
                t.join(timeout=1.0)
        self.events.put({"event": "exit", "returncode": rc, "stderr": self.stderr_text()})

    def _read_stderr(self) -> None:
        try:
            for line in self.proc.stderr:
                line = line.rstrip()
                if line:
                    self.stderr_tail.append(line)
        except (OSError, ValueError):
            pass
