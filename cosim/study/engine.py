"""The study engine on Ray: one Ray task per episode, each running ``cosim run`` as a fresh process.

libsumo allows one simulation per process: every episode's simulator is a new ``cosim run`` subprocess of
the task, so Ray's worker processes are reused from one episode to the next (a fresh worker per episode
would add its start-up, about 0.7 CPU seconds of importing Ray, to every episode). Each task reserves CPUs for
the simulator and its controllers.

Without an address a local Ray instance is started with ``workers × cpus`` CPUs; with one, the study runs on
that cluster. The driver keeps at most ``workers`` episodes in flight, writes each finished episode's files
into ``OUT/CELL/sSEED`` on its own machine, and rewrites ``OUT/episodes.parquet`` after each.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from cosim.core.errors import UserError
from cosim.study import results
from cosim.study.episode import EpisodeTask, argv
from cosim.study.episode import run as run_task
from cosim.study.spec import Episode, Study, derived_scenario

NODE_RETRIES = 3
"""Ray re-runs an episode whose worker or node died this many times (system failures, not failed runs)."""
STOP_WAIT_S = 30.0
"""After Ctrl-C: how long the running episodes get to stop their runs [s]."""
EPISODE_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
"""Environment of every episode's processes: one thread per numeric library, since the simulator and each
controller are processes of their own and the episode's CPUs are reserved for all of them."""


def episode(task: EpisodeTask) -> dict:
    """The Ray task: one attempt of one episode (:func:`cosim.study.episode.run`) with :data:`EPISODE_ENV`."""
    os.environ.update(EPISODE_ENV)
    return run_task(task)


@dataclass(frozen=True)
class StudyConfig:
    """``cosim study`` arguments."""

    study: Study
    out: Path
    workers: int | None = None
    """Episodes at once (default: the CPUs of this machine, or of the cluster, over ``episode.cpus``)."""
    address: str | None = None
    """A running Ray cluster (``ray start --head``); None starts a local instance."""
    progress: bool = True


class Progress:
    """A tqdm bar with episodes done, failed and running, and the ETA (stderr)."""

    def __init__(self, total: int, enabled: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, unit="episode", disable=not enabled, file=sys.stderr, dynamic_ncols=True)
        self.done = self.failed = self.running = 0

    def update(self, done: int = 0, failed: int = 0, running: int = 0) -> None:
        """Count episodes (done and failed advance the bar) and redraw."""
        self.done += done
        self.failed += failed
        self.running += running
        self.bar.set_postfix_str(f"done {self.done} failed {self.failed} running {self.running}", refresh=False)
        self.bar.update(done + failed)
        self.bar.refresh()

    def note(self, line: str) -> None:
        """Print a line above the bar (stderr)."""
        self.bar.write(line, file=sys.stderr)

    def close(self) -> None:
        """Leave the bar as it ends."""
        self.bar.close()


class Engine:
    """Runs a study's unfinished episodes on Ray and records them."""

    def __init__(self, cfg: StudyConfig) -> None:
        self.cfg = cfg
        self.study = cfg.study
        self.out = cfg.out
        self.episodes = self.study.episodes()
        self.scenarios = {c.name: derived_scenario(c, self.study.source) for c in self.study.cells()}
        self.rows: dict[str, list[dict]] = {}
        self.nodes: dict[str, str] = {}

    def folder(self, ep: Episode) -> Path:
        """The episode's run folder on this machine."""
        return self.out / ep.cell.name / f"s{ep.seed}"

    def task(self, ep: Episode, attempt: int) -> EpisodeTask:
        """The Ray task's argument for one attempt (a fresh run id: episodes never hear each other)."""
        e = self.study.episode
        rid = f"{self.study.name}-{ep.cell.name}-s{ep.seed}-a{attempt}-{uuid.uuid4().hex[:8]}"
        return EpisodeTask(ep.key, self.scenarios[ep.cell.name], ep.cell.controller, ep.seed, rid, e.deadline_ms,
                           e.timeout_s, e.steps, e.fallback, time.time(), e.all_steps)

    def record(self, ep: Episode, task: EpisodeTask, res: dict | None, attempt: int, error: str | None,
               final: bool) -> str | None:
        """Write an attempt's files and record into the episode folder; the failure, or None if it is ok."""
        folder = self.folder(ep)
        tmp = folder.with_name(f".{folder.name}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        files = (res or {}).get("files", {})
        for name, data in files.items():
            (tmp / Path(name).name).write_bytes(data)
        if "scenario.toml" not in files:
            (tmp / "scenario.toml").write_text(task.scenario_toml)
        if error is None and res is not None:
            error = results.failure(tmp, res)
        if error is not None and not final:
            shutil.rmtree(tmp, ignore_errors=True)
            return error
        res = res or {}
        rec = {
            "status": "ok" if error is None else "failed",
            "error": error,
            "attempts": attempt,
            "study": self.study.name,
            "cell": ep.cell.name,
            "scenario": ep.cell.scenario,
            "axes": dict(ep.cell.axes),
            "controller": ep.cell.controller,
            "seed": ep.seed,
            "run_id": task.run_id,
            "node": self.node_name(res.get("node_id")) or res.get("host"),
            "node_id": res.get("node_id"),
            "worker_pid": res.get("pid"),
            "returncode": res.get("returncode"),
            "timed_out": res.get("timed_out"),
            "stderr_tail": res.get("stderr_tail"),
            "submitted_at": task.submitted_at,
            "task_start_s": _dt(res.get("task_started_at"), task.submitted_at),
            "engine_overhead_s": _dt(res.get("run_started_at"), task.submitted_at),
            "task_to_run_s": _dt(res.get("run_started_at"), res.get("task_started_at")),
            "wall_time_s": _dt(res.get("run_ended_at"), res.get("run_started_at")),
            "argv": _here(["cosim", *argv(task, Path("."))[3:]]),  # paths relative to the episode folder
        }
        (tmp / results.RECORD).write_text(json.dumps(rec, indent=1))
        old = folder.with_name(f".{folder.name}.old")
        if folder.exists():  # a failed earlier attempt's record, replaced by this one
            shutil.rmtree(old, ignore_errors=True)
            folder.rename(old)
        tmp.rename(folder)
        shutil.rmtree(old, ignore_errors=True)
        self.rows[ep.key] = results.rows(ep, folder)
        self.write_table()
        return error

    def node_name(self, node_id: str | None) -> str | None:
        """A Ray node's name (``ray start --node-name``; by default its address)."""
        if node_id is None:
            return None
        if node_id not in self.nodes:
            import ray

            self.nodes.update({n["NodeID"]: n.get("NodeName") or n.get("NodeManagerAddress") for n in ray.nodes()})
        return self.nodes.get(node_id)

    def keep_study_file(self) -> None:
        """Copy the study file into the output folder: ``study.toml``, or ``study-N.toml`` if it changed."""
        text = Path(self.study.source).read_text()
        for n in range(1, 10_000):
            f = self.out / ("study.toml" if n == 1 else f"study-{n}.toml")
            if not f.exists():
                f.write_text(text)
                return
            if f.read_text() == text:
                return

    def write_table(self) -> None:
        """Rewrite ``episodes.parquet`` with every recorded episode of the study, in study order."""
        rows = [r for ep in self.episodes for r in self.rows.get(ep.key, [])]
        results.write_table(self.out, rows)

    def run(self) -> int:
        """Run every unfinished episode; 0 when all are ok, 1 when some failed, 130 on Ctrl-C."""
        self.out.mkdir(parents=True, exist_ok=True)
        todo = []
        for ep in self.episodes:
            f = self.folder(ep)
            if results.read_record(f) is not None:
                self.rows[ep.key] = results.rows(ep, f)
            if not results.finished(f):
                todo.append(ep)
        self.keep_study_file()
        self.write_table()
        skipped = len(self.episodes) - len(todo)
        print(f"cosim study: {self.study.name}: {len(self.episodes)} episodes, {skipped} finished earlier, "
              f"{len(todo)} to run", file=sys.stderr, flush=True)
        if not todo:
            return 0
        import ray

        cpus = self.study.episode.cpus
        env = {"RAY_USAGE_STATS_ENABLED": "0"}
        os.environ.update(env)
        if self.cfg.address is None:
            workers = self.cfg.workers or max(1, int((os.cpu_count() or 1) // cpus))
            ray.init(address="local", num_cpus=workers * cpus, include_dashboard=False, log_to_driver=False,
                     configure_logging=False, _node_ip_address="127.0.0.1")
        else:
            try:
                ray.init(address=self.cfg.address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise UserError(f"--address {self.cfg.address}: no Ray cluster there ({e})") from None
            total = ray.cluster_resources().get("CPU", 1)
            workers = self.cfg.workers or max(1, int(total // cpus))
        remote = ray.remote(num_cpus=cpus, max_retries=NODE_RETRIES, retry_exceptions=False,
                            scheduling_strategy="SPREAD")(episode)
        bar = Progress(len(todo), self.cfg.progress)
        pending = [(ep, 1) for ep in todo]
        flight: dict = {}
        failed = 0
        # Ctrl-C sets a flag the loop checks between waits (at most a second apart): a KeyboardInterrupt
        # raised inside Ray's own calls can leave its task bookkeeping half done
        interrupted = threading.Event()
        previous = signal.signal(signal.SIGINT, lambda *_: interrupted.set())
        try:
            while (pending or flight) and not interrupted.is_set():
                while pending and len(flight) < workers:
                    ep, attempt = pending.pop(0)
                    t = self.task(ep, attempt)
                    flight[remote.remote(t)] = (ep, attempt, t)
                    bar.update(running=1)
                ready, _ = ray.wait(list(flight), num_returns=1, timeout=1.0)
                for ref in ready:
                    ep, attempt, t = flight.pop(ref)
                    bar.update(running=-1)
                    try:
                        res, err = ray.get(ref), None
                    except ray.exceptions.RayError as e:  # the worker or node died more than NODE_RETRIES times
                        res, err = None, f"engine: {type(e).__name__}: {str(e).strip().splitlines()[0]}"
                    final = attempt > self.study.episode.retries
                    err = self.record(ep, t, res, attempt, err, final)
                    if err is None:
                        bar.update(done=1)
                    elif final:
                        failed += 1
                        bar.update(failed=1)
                        bar.note(f"cosim study: {ep.key} failed after {attempt} attempt(s): {err}")
                    else:
                        pending.insert(0, (ep, attempt + 1))
            if interrupted.is_set():
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            bar.close()
            print(f"cosim study: stopping {len(flight)} running episode(s); run the same command to resume",
                  file=sys.stderr, flush=True)
            for ref in flight:
                ray.cancel(ref)
            _, stuck = ray.wait(list(flight), num_returns=len(flight), timeout=STOP_WAIT_S)
            for ref in stuck:  # a finished task's worker lives on for the next one: only stuck ones are killed
                ray.cancel(ref, force=True)
            return 130
        finally:
            signal.signal(signal.SIGINT, previous)
            bar.close()
            ray.shutdown()
        done = len(todo) - failed
        print(f"cosim study: {done} episode(s) run, {failed} failed; results in {self.out / results.TABLE}",
              file=sys.stderr)
        return 1 if failed else 0


def _dt(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else round(a - b, 4)


def main(cfg: StudyConfig) -> int:
    """``cosim study``."""
    if cfg.workers is not None and cfg.workers < 1:
        raise UserError(f"--workers {cfg.workers}: expected a positive number of episodes at once")
    return Engine(cfg).run()


def _here(cmd: list[str]) -> list[str]:
    """An attempt's command with ``--out`` at the episode folder, where its files are kept."""
    i = cmd.index("--out") + 1
    return [*cmd[:i], ".", *cmd[i + 1:]]
