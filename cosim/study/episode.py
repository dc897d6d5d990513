"""One episode as run inside a Ray task: a real ``cosim run`` subprocess.

It runs in a temporary folder of the worker's machine; the run folder's files go back to the driver as bytes
(no shared disk needed).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

STOP_GRACE_S = 20.0
"""How long a stopped ``cosim run`` may take to write its summary and stop its controllers [s]."""


@dataclass(frozen=True)
class EpisodeTask:
    """Everything a worker needs for one attempt of one episode (no files of the driver's machine)."""

    key: str
    scenario_toml: str
    controller: str
    seed: int
    run_id: str
    deadline_ms: float
    timeout_s: float
    steps: int | None
    fallback: str
    submitted_at: float
    """Wall clock of the driver when the task was submitted [s since the epoch]."""
    all_steps: bool = False
    """``cosim run --all-steps``: the whole time limit (AVs leave at their road's end)."""


RUN_SUBDIR = "run"
"""Where an attempt's ``cosim run`` writes, inside the attempt's temporary folder."""


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Ask Linux to send SIGINT to ``cosim run`` when its worker dies (a node stopped, a cancelled task)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGINT)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def argv(task: EpisodeTask, folder: Path) -> list[str]:
    """The ``cosim run`` command line of an attempt: ``folder/scenario.toml`` run into ``folder/run``.

    The run gets a folder of its own: ``cosim run`` refuses to write into a folder that holds other files.
    """
    a = [sys.executable, "-m", "cosim", "run", str(folder / "scenario.toml"), "--controller", task.controller,
         "--seed", str(task.seed), "--out", str(folder / RUN_SUBDIR), "--run-id", task.run_id,
         "--deadline-ms", repr(task.deadline_ms), "--fallback", task.fallback]
    a += ["--steps", str(task.steps)] if task.steps is not None else []
    return a + (["--all-steps"] if task.all_steps else [])


def run(task: EpisodeTask) -> dict:
    """Run one attempt; its exit code, output tails, timings and the run folder's files."""
    started = time.time()
    node_id = _node_id()
    folder = Path(tempfile.mkdtemp(prefix="cosim-episode-"))
    try:
        (folder / "scenario.toml").write_text(task.scenario_toml, encoding="utf-8")
        cmd = argv(task, folder)
        run_started = time.time()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=_die_with_parent if sys.platform == "linux" else None)
        timed_out = False
        try:
            out, err = p.communicate(timeout=task.timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
            out, err = _stop(p)
        except BaseException:  # a cancelled task (KeyboardInterrupt): the run writes its summary, then stops
            _stop(p)
            raise
        ended = time.time()
        run_dir = folder / RUN_SUBDIR
        files = {"scenario.toml": (folder / "scenario.toml").read_bytes()}
        if run_dir.is_dir():
            files.update({f.name: f.read_bytes() for f in sorted(run_dir.iterdir()) if f.is_file()})
        return {
            "returncode": p.returncode,
            "timed_out": timed_out,
            "stdout_tail": out[-2000:],
            "stderr_tail": err[-4000:],
            "host": socket.gethostname(),
            "node_id": node_id,
            "pid": os.getpid(),
            "task_started_at": started,
            "run_started_at": run_started,
            "run_ended_at": ended,
            "files": files,
        }
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _node_id() -> str | None:
    """The Ray node this task runs on (None outside Ray)."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
    except Exception:  # no Ray here
        return None


def _stop(p: subprocess.Popen) -> tuple[str, str]:
    """SIGINT (the run records its summary and stops its controllers), then SIGKILL after a grace period."""
    p.send_signal(signal.SIGINT)
    try:
        return p.communicate(timeout=STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()
