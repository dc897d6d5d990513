"""`cosim study --workers 2` against `--workers 1` on one parking study, side by side in one run.

    python bench/study_workers.py --out /tmp/study-bench                # 40 episodes each way
    python bench/study_workers.py --seeds 10 --steps 60 --out /tmp/sb   # a quick look
    python bench/study_workers.py --modes 1 --seeds 4 --out /tmp/sb     # one mode's CPU accounting only

Runs the same study (parking-6x4, one controller, seeds 1..N, a short time limit) into two fresh folders,
once with one episode at a time and once with two, and prints the wall-time ratio, whether every episode's
outcome and trajectories.csv are identical, how many episodes missed a deadline (fallback steps, after
which trajectories may differ), and the engine's per-episode overhead (Ray task submitted to `cosim run`
started).

CPU accounting, independent of other jobs on the machine: this process is the child subreaper of
everything `cosim study` starts (Ray's processes stay in its tree), and reads each descendant's CPU time
from /proc every SAMPLE_S (a process's last SAMPLE_S before it exits is not counted; Ray's raylet reaps
its workers without their resource usage, so RUSAGE_CHILDREN cannot give the total). Per mode it prints
the CPU seconds per process kind (per episode for the episode's processes), the cores the study used on
average (CPU / wall), the time they waited for a CPU (/proc/PID/schedstat: contention), and the cores the
rest of the machine used meanwhile. On C cores the ratio cannot go below max(1/workers, cores used by
`--workers 1` / C): that bound is printed beside the measured ratio.
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

OUTCOME = ("reached", "time_to_goal_s", "collisions", "fallback_steps", "position_error_m", "heading_error_deg")
SAMPLE_S = 0.05
"""How often the descendants' CPU times are read [s]."""
RECHECK = 40
"""A process's kind is read again from its command line during its first this many samples."""
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
"""One /proc CPU-time tick [s]."""
KINDS = {  # a process's name (Ray renames its workers and agents), executable, script or cosim command → kind
    "ray::DashboardAgent": "dashboard agent",
    "ray::RuntimeEnvAgent": "runtime env agent",
    "ray::": "ray worker",
    "raylet": "raylet",
    "gcs_server": "gcs",
    "default_worker.py": "ray worker",
    "setup_worker.py": "ray worker",
    "dashboard/agent.py": "dashboard agent",
    "runtime_env/agent/main.py": "runtime env agent",
    "dashboard/dashboard.py": "dashboard",
    "log_monitor.py": "log monitor",
    "monitor.py": "autoscaler monitor",
    "cosim run": "simulator",
    "cosim controller": "controller",
    "cosim study": "driver",
}
EPISODE_KINDS = ("simulator", "controller", "ray worker")
"""Process kinds started once per episode (their CPU is also shown per episode)."""


def kind_of(cmdline: str) -> str:
    """The kind of a process from its command line (``other: NAME`` if none matches)."""
    argv = cmdline.split()
    if not argv:
        return "other: ?"
    if argv[0].startswith("ray::"):
        return KINDS.get(argv[0], "ray worker")
    exe = Path(argv[0]).name
    if exe in KINDS:
        return KINDS[exe]
    if exe.startswith("python"):
        rest = [a for a in argv[1:] if not a.startswith("-") or a == "-m"]
        if rest[:1] == ["-m"] and rest[1:2] == ["cosim"] and len(rest) > 2:
            return KINDS.get(f"cosim {rest[2]}", f"other: cosim {rest[2]}")
        if rest:
            for script, kind in KINDS.items():
                if rest[0].endswith("/" + script):
                    return kind
            return "other: " + Path(rest[0]).name
    return "other: " + exe


@dataclass
class Proc:
    """One descendant process as last sampled."""

    kind: str
    cpu_s: float = 0.0
    """User + system CPU time [s]."""
    threads: int = 0
    """Most threads seen at once."""
    waited_s: float = 0.0
    """Time its threads were runnable but waited for a CPU (the machine's contention) [s]."""
    samples: int = 0


@dataclass
class Accounting:
    """CPU accounting of every process below this one while a command runs."""

    procs: dict[tuple[int, int], Proc] = field(default_factory=dict)
    """(pid, start tick) → the process."""
    machine_busy_s: float = 0.0
    """CPU time every process on the machine used meanwhile (/proc/stat) [s]."""
    wall_s: float = 0.0

    def by_kind(self) -> dict[str, tuple[float, float, int, int]]:
        """Kind → (CPU seconds, seconds waited for a CPU, processes, most threads of one process)."""
        out: dict[str, tuple[float, float, int, int]] = {}
        for p in self.procs.values():
            cpu, waited, n, th = out.get(p.kind, (0.0, 0.0, 0, 0))
            out[p.kind] = (cpu + p.cpu_s, waited + p.waited_s, n + 1, max(th, p.threads))
        return out

    @property
    def total_cpu_s(self) -> float:
        """CPU time of every process sampled [s]."""
        return sum(p.cpu_s for p in self.procs.values())

    @property
    def cores(self) -> float:
        """Cores the tree used on average."""
        return self.total_cpu_s / self.wall_s


def _stat(pid: str) -> tuple[int, int, float, int] | None:
    """A process's parent, start tick, CPU seconds and threads (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            s = f.read().decode(errors="replace")
    except OSError:
        return None
    f_ = s[s.rindex(")") + 2:].split()
    return int(f_[1]), int(f_[19]), (int(f_[11]) + int(f_[12])) * TICK_S, int(f_[17])


def _run_delay_s(pid: str) -> float:
    """How long the process's threads have waited for a CPU while runnable (/proc/PID/schedstat) [s]."""
    try:
        with open(f"/proc/{pid}/schedstat", "rb") as f:
            return int(f.read().split()[1]) / 1e9
    except (OSError, IndexError, ValueError):
        return 0.0


def _cmdline(pid: str) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def _machine_busy_s() -> float:
    """CPU time spent by every process on the machine since boot (/proc/stat: all but idle and iowait) [s]."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    return (sum(v) - v[3] - v[4]) * TICK_S


def run_accounted(cmd: list[str], env: dict) -> Accounting:
    """Run ``cmd`` to its end and account the CPU of everything it starts."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER: orphaned descendants (Ray's processes) stay ours
    acct = Accounting()
    me = os.getpid()
    tree: dict[str, int] = {}  # pid → start tick of the descendants seen
    outside: set[str] = set()
    m0, t0 = _machine_busy_s(), time.perf_counter()
    p = subprocess.Popen(cmd, env=env)
    stop = threading.Event()

    def sample() -> None:
        while True:
            last = stop.is_set()
            for pid in os.listdir("/proc"):
                if not pid.isdigit() or pid in outside:
                    continue
                st = _stat(pid)
                if st is None:
                    continue
                ppid, start, cpu, threads = st
                if tree.get(pid) != start:
                    if ppid != me and str(ppid) not in tree:
                        outside.add(pid)
                        continue
                    tree[pid] = start
                key = (int(pid), start)
                proc = acct.procs.get(key)
                if proc is None:
                    proc = acct.procs[key] = Proc(kind_of(_cmdline(pid)))
                if proc.samples < RECHECK and (cmd := _cmdline(pid)):  # its parent's image until it execs
                    proc.kind = kind_of(cmd)
                proc.samples += 1
                proc.cpu_s = max(proc.cpu_s, cpu)
                proc.waited_s = max(proc.waited_s, _run_delay_s(pid))
                proc.threads = max(proc.threads, threads)
            if last:
                return
            stop.wait(SAMPLE_S)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    p.wait()
    acct.wall_s = time.perf_counter() - t0
    deadline = time.monotonic() + 60.0  # Ray's processes end shortly after the driver
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            time.sleep(0.05)
    stop.set()
    th.join()
    acct.machine_busy_s = _machine_busy_s() - m0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit code {p.returncode}")
    return acct


def study_file(folder: Path, controller: str, seeds: int, steps: int) -> Path:
    f = folder / "bench-workers.toml"
    f.write_text(f'name = "bench-workers"\nscenarios = ["parking-6x4"]\ncontrollers = ["{controller}"]\n'
                 f"seeds = {{ first = 1, count = {seeds} }}\n[episode]\nsteps = {steps}\ntimeout_s = 600\n"
                 "retries = 0\n")
    return f


def run(study: Path, out: Path, workers: int) -> Accounting:
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return run_accounted([sys.executable, "-m", "cosim", "study", str(study), "--out", str(out), "--workers",
                          str(workers), "--no-progress"], env)


def episodes(out: Path) -> dict[str, dict]:
    eps = {}
    for rec in sorted(out.glob("*/s*/study.json")):
        d = rec.parent
        s = json.loads((d / "summary.json").read_text())
        eps[f"{d.parent.name}/{d.name}"] = {
            "record": json.loads(rec.read_text()),
            "outcome": [[a["id"], *(a.get(k) for k in OUTCOME)] for a in s["avs"]] + [s["collisions"]],
            "fallback": s["fallback_steps"],
            "sha": hashlib.sha256((d / "trajectories.csv").read_bytes()).hexdigest(),
        }
    return eps


def report_mode(workers: int, acct: Accounting, eps: dict[str, dict]) -> None:
    """One mode's wall time, CPU by process kind, cores used, and the other jobs' load meanwhile."""
    n = len(eps)
    kinds = acct.by_kind()
    print(f"--workers {workers}: wall {acct.wall_s:.1f} s, CPU {acct.total_cpu_s:.1f} s "
          f"({acct.total_cpu_s / n:.2f} s per episode), cores used {acct.cores:.2f}; "
          f"rest of the machine meanwhile {(acct.machine_busy_s - acct.total_cpu_s) / acct.wall_s:.2f} cores")
    walls = [e["record"]["wall_time_s"] for e in eps.values()]
    over = [e["record"]["engine_overhead_s"] for e in eps.values()]
    print(f"  cosim run wall per episode: median {statistics.median(walls):.2f} s; engine overhead median "
          f"{statistics.median(over):.2f} s, max {max(over):.2f} s")
    episode_cpu = sum(kinds.get(k, (0.0, 0.0, 0, 0))[0] for k in EPISODE_KINDS)
    sim_wait = kinds.get("simulator", (0.0, 0.0, 0, 0))[1]
    print(f"  episode processes ({', '.join(EPISODE_KINDS)}): {episode_cpu / n:.2f} CPU s per episode, "
          f"{episode_cpu / sum(walls):.2f} cores while their cosim run ran; the simulator waited "
          f"{sim_wait / n:.2f} s per episode for a CPU")
    print(f"  {'process kind':<22} {'CPU s':>8} {'per episode':>12} {'waited s':>9} {'processes':>10} {'threads':>8}")
    for k, (cpu, waited, procs, threads) in sorted(kinds.items(), key=lambda kv: -kv[1][0]):
        print(f"  {k:<22} {cpu:8.2f} {cpu / n:12.3f} {waited:9.2f} {procs:10d} {threads:8d}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--controller", default="reference")
    ap.add_argument("--modes", default="1,2", help="comma-separated --workers values to run (default 1,2)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/study-bench"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    study = study_file(args.out, args.controller, args.seeds, args.steps)
    cores = os.cpu_count() or 1
    modes = [int(m) for m in args.modes.split(",")]
    git = subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[1]), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True).stdout.strip()
    print(f"episodes: {args.seeds} ({args.controller}, parking-6x4, {args.steps} steps); commit {git}; "
          f"{cores} cores; load average at start {os.getloadavg()[0]:.2f}", flush=True)
    accts, eps = {}, {}
    for w in modes:
        accts[w] = run(study, args.out / f"w{w}", w)
        eps[w] = episodes(args.out / f"w{w}")
        assert len(eps[w]) == args.seeds, "the run must hold every episode"
        report_mode(w, accts[w], eps[w])
    if 1 in accts:
        a1 = accts[1]
        c1 = a1.cores
        print(f"CPU bound: --workers 1 uses {c1:.2f} cores, so on {cores} cores --workers W takes at least "
              f"max(1/W, {c1:.2f}/{cores}) of its wall time: "
              + ", ".join(f"W={w}: {max(1 / w, c1 / cores):.2f}" for w in modes if w > 1))
        # one episode at a time, the simulator is the critical path but while it waits for its controllers:
        # its waits for a CPU are what the other jobs on the machine added to the wall time
        quiet = a1.wall_s - a1.by_kind().get("simulator", (0.0, 0.0, 0, 0))[1]
        print(f"--workers 1 without the simulator's waits for a CPU: {quiet:.1f} s, {a1.total_cpu_s / quiet:.2f} "
              f"cores (the machine to itself: about these; bound W=2: {max(0.5, a1.total_cpu_s / quiet / cores):.2f})")
    if len(modes) < 2:
        return 0
    w1, w2 = modes[0], modes[1]
    a, b = eps[w1], eps[w2]
    t1, t2 = accts[w1].wall_s, accts[w2].wall_s
    missed = sorted(k for k in a if a[k]["fallback"] or b[k]["fallback"])
    same_outcome = sum(a[k]["outcome"] == b[k]["outcome"] for k in a)
    same_traj = sum(a[k]["sha"] == b[k]["sha"] for k in a)
    differ_clean = sorted(k for k in a if a[k]["sha"] != b[k]["sha"] and k not in missed)
    over = [e["record"]["engine_overhead_s"] for run_ in (a, b) for e in run_.values()]
    inner = [e["record"].get("task_to_run_s") for run_ in (a, b) for e in run_.values()]
    inner = [x for x in inner if x is not None]
    print(f"wall time: --workers {w1} {t1:.1f} s, --workers {w2} {t2:.1f} s, ratio {t2 / t1:.2f}")
    print(f"CPU: --workers {w1} {accts[w1].total_cpu_s:.1f} s, --workers {w2} {accts[w2].total_cpu_s:.1f} s; "
          f"cores used {accts[w1].cores:.2f} and {accts[w2].cores:.2f}")
    print(f"identical outcomes: {same_outcome}/{len(a)}; identical trajectories.csv: {same_traj}/{len(a)}")
    print(f"episodes with a missed deadline (fallback steps) in either run: {len(missed)} {' '.join(missed)}")
    print(f"trajectories differing without a missed deadline: {len(differ_clean)} {' '.join(differ_clean)}")
    print(f"engine overhead (task submitted to cosim run started): median {statistics.median(over):.2f} s, "
          f"max {max(over):.2f} s over {len(over)} episodes")
    if inner:
        print(f"task started to cosim run started: median {statistics.median(inner):.3f} s, max {max(inner):.3f} s")
    return 0 if not differ_clean else 1


if __name__ == "__main__":
    sys.exit(main())
