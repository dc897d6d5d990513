"""Fault injection: every fault and bad input of docs/reliability.md, injected into real runs.

Each case starts a real ``cosim run`` (libsumo, zenoh, controller processes), injects one fault, and
reads the run folder afterwards: steps the summary reports vs steps in trajectories.csv (lost steps),
hostile commands that were applied (from bus.log), rejected messages by reason, fallback steps, and how
the simulator exited. Prints a markdown table.

A hostile publisher first waits until it sees the simulator's liveliness token (so its messages have a
route), then publishes until the simulator has recorded what it sent (``bus.log``) or the run ends; each
row says how many hostile messages were sent and how many the simulator saw. A case whose fault left no
trace in the run (nothing seen, no fallback, no lost controller, no stop) is marked ``NOT EXERCISED`` and
the command exits with 1.

Run: ``python bench/faults.py [PART-OF-A-NAME ...]`` (all cases: a few minutes on 2 cores).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cosim.core import bus
from cosim.recorder import read_bus_log, scan_bus_log

ROAD_2AV = """
network = "unmarked-road"
[[av]]
id = "av0"
goal = "exit"
[[av]]
id = "av1"
goal = "exit"
[[flow]]
type = "car"
route = "west"
vehs_per_hour = 300
"""
MARK = 12345.0
"""compute_ms of every hostile command: an applied one would show in bus.log."""


class Case:
    """One injected fault: a run, a fault, the row of results."""

    def __init__(
        self, tmp: Path, name: str, *args: str, steps: int = 300, scenario: str | None = None, env: dict | None = None
    ) -> None:
        self.name, self.out = name, tmp / "".join(ch if ch.isalnum() else "_" for ch in name)
        self.sent = 0
        """Hostile messages published."""
        self.rid = f"f{abs(hash(name)) % 10**8}{os.getpid()}"
        if scenario is None:
            scenario = str(tmp / "road2.toml")
        self.ep = f"tcp/127.0.0.1:{bus.free_tcp_port()}"
        self.argv = [
            "cosim",
            "run",
            scenario,
            "--controller",
            "reference",
            "--steps",
            str(steps),
            "--out",
            str(self.out),
            "--run-id",
            self.rid,
            "--listen",
            self.ep,
            *args,
        ]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", *self.argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **(env or {})},
        )

    def steps_done(self) -> int:
        t = self.out / "trajectories.csv"
        if not t.exists():
            return 0
        lines = t.read_text().splitlines()
        return int(lines[-1].split(",")[0]) if len(lines) > 1 and lines[-1][:1].isdigit() else 0

    def wait_steps(self, n: int, timeout: float = 120) -> None:
        t0 = time.monotonic()
        while self.steps_done() < n:
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise RuntimeError(f"{self.name}: run ended or stalled before step {n}: {self.proc.stderr.read()}")
            time.sleep(0.02)

    def controller_pid(self, av: str) -> int:
        r = subprocess.run(
            ["pgrep", "-f", f"cosim controller --run {self.rid} --av {av} "], capture_output=True, text=True
        )
        return int(r.stdout.split()[0])

    def token(self, av: str) -> str:
        env = open(f"/proc/{self.controller_pid(av)}/environ").read().split("\0")
        return next(x.split("=", 1)[1] for x in env if x.startswith("COSIM_TOKEN="))

    def seen(self) -> int:
        """Hostile messages the simulator has recorded so far: rejected, dropped, or applied (marked)."""
        try:
            records = scan_bus_log(self.out / "bus.log").records
        except OSError:
            return 0
        return sum(1 for kind, *_, payload in records
                   if kind in ("rejected", "dropped") or kind == "cmd" and _marked(payload))

    def finish(self) -> dict:
        try:
            self.proc.wait(timeout=300)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        err = self.proc.stderr.read()
        s = json.loads((self.out / "summary.json").read_text())
        recorded = self.steps_done()
        log = read_bus_log(self.out / "bus.log")
        applied_bad = sum(1 for kind, *_, payload in log if kind == "cmd" and _marked(payload))
        lines = (self.out / "events.jsonl").read_text().splitlines()
        events = [json.loads(line)["event"] for line in lines if line]
        return {
            "sent": self.sent,
            "seen": sum(s.get("rejected_messages", {}).values()) + s["dropped_commands"] + applied_bad,
            "events": events,
            "status": s.get("status"),
            "fault": self.name,
            "exit": self.proc.returncode,
            "steps": s["steps"],
            "lost": s["steps"] - recorded,
            "interrupted": s["interrupted"],
            "fallback": s["fallback_steps"],
            "dropped": s["dropped_commands"],
            "rejected": s.get("rejected_messages", {}),
            "applied_hostile": applied_bad,
            "traceback": "Traceback" in err,
            "error": (s.get("error") or "")[:90],
        }


def _marked(payload: bytes) -> bool:
    try:
        return bus.decode(payload, bus.Command).compute_ms == MARK
    except Exception:
        return False


def hostile(case: Case, make: callable, n: int, av: str = "av0", timeout: float = 60.0) -> int:
    """Publish ``n`` rounds of ``make(step) -> list[bytes]`` on ``av``'s command key, aimed at the current step.

    Waits for the simulator's liveliness token first, then for the simulator to record most of what was sent.
    """
    with bus.open_session(bus.BusConfig(connect=(case.ep,))) as s:
        t0 = time.monotonic()
        while not list(s.liveliness().get(bus.key_sim(case.rid), timeout=1.0)):
            if case.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise RuntimeError(f"{case.name}: the simulator's token never appeared")
        pub = s.declare_publisher(bus.key_cmd(case.rid, av))
        for _ in range(n):
            if case.proc.poll() is not None:
                break
            for payload in make(case.steps_done()):
                pub.put(payload)
                case.sent += 1
            time.sleep(0.001)
        t0 = time.monotonic()
        while case.proc.poll() is None and case.seen() < case.sent // 2 and time.monotonic() - t0 < timeout:
            time.sleep(0.05)
    return case.sent


EXERCISED = {
    "controller SIGKILL": lambda r: "controller_lost" in r["events"],
    "controller hung 2 s (SIGSTOP)": lambda r: r["fallback"] > 0,
    "controller slow: 500 ms every 10th step": lambda r: r["fallback"] > 0,
    "controller raises every 10th step": lambda r: r["fallback"] > 0,
    "controller killed, then restarted": lambda r: "controller_joined" in r["events"],
    "SIGTERM mid-run": lambda r: r["status"] == "interrupted",
    "SIGINT (Ctrl-C) mid-run": lambda r: r["status"] == "interrupted",
}
"""Per case without hostile messages: the trace its fault must leave in the run; hostile cases must be seen."""


def exercised(r: dict) -> bool:
    """Whether the case's fault reached the simulator."""
    if r["fault"] in EXERCISED:
        return EXERCISED[r["fault"]](r)
    if r["fault"].startswith("SUMO fails"):
        return r["status"] == "failed"
    return r["sent"] > 0 and r["seen"] > 0


def cmd(rid: str, step: int, token: str, throttle: float = 1.0, steer: float = 0.0, **kw) -> bytes:
    base = dict(
        version=bus.SCHEMA_VERSION,
        run=rid,
        step=step,
        t=0.0,
        av="av0",
        throttle=throttle,
        steer=steer,
        compute_ms=MARK,
        token=token,
    )
    base.update(kw)
    return bus.encode(bus.Command(**base))


def want(name: str) -> bool:
    """Whether the case runs: every case, or those whose name contains one of the command's arguments."""
    return not sys.argv[1:] or any(a in name for a in sys.argv[1:])


def main() -> int:
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        (tmp / "road2.toml").write_text(ROAD_2AV)
        if want('controller SIGKILL'):
            c = Case(tmp, "controller SIGKILL", steps=400)
            c.wait_steps(50)
            os.kill(c.controller_pid("av0"), signal.SIGKILL)
            rows.append(c.finish())

        if want('controller hung 2 s (SIGSTOP)'):
            c = Case(tmp, "controller hung 2 s (SIGSTOP)", "--deadline-ms", "100", steps=300)
            c.wait_steps(30)
            pid = c.controller_pid("av1")
            os.kill(pid, signal.SIGSTOP)
            time.sleep(2.0)
            os.kill(pid, signal.SIGCONT)
            rows.append(c.finish())

        if want('controller slow: 500 ms every 10th step'):
            c = Case(
                tmp,
                "controller slow: 500 ms every 10th step",
                "--controller",
                "slow",
                steps=200,
                env={"COSIM_SLOW_EVERY": "10", "COSIM_SLOW_MS": "500"},
            )
            rows.append(c.finish())

        if want('controller raises every 10th step'):
            c = Case(tmp, "controller raises every 10th step", "--controller", "crash", steps=200)
            rows.append(c.finish())

        if want('controller killed, then restarted'):
            c = Case(tmp, "controller killed, then restarted", steps=5000)
            c.wait_steps(30)
            tok = c.token("av0")
            os.kill(c.controller_pid("av0"), signal.SIGKILL)
            c.wait_steps(c.steps_done() + 30)
            again = subprocess.Popen(
                [sys.executable, "-m", "cosim", "controller", "--run", c.rid, "--av", "av0", "--connect", c.ep],
                env={**os.environ, "COSIM_TOKEN": tok},
            )
            rows.append(c.finish())
            again.wait(timeout=30)

        if want('intruder without the token'):
            c = Case(tmp, "intruder without the token", steps=1500)
            c.wait_steps(5)
            hostile(c, lambda k: [cmd(c.rid, j, "guess", 5.0, 0.7) for j in range(k, k + 3)], 400)
            rows.append(c.finish())

        if want('bad messages with the token'):
            c = Case(tmp, "bad messages with the token", steps=1500)
            c.wait_steps(5)
            tok = c.token("av0")
            hostile(
                c,
                lambda k: [
                    b"\x00garbage",
                    b"",
                    cmd(c.rid, k, tok, version=bus.SCHEMA_VERSION + 1),
                    cmd(c.rid, k, tok, throttle=float("nan")),
                    cmd(c.rid, k, tok, steer=float("inf")),
                    cmd(c.rid, k, tok, throttle=99.0),
                    cmd(c.rid, k, tok, steer=-3.0),
                    cmd("another-run", k, tok),
                    cmd(c.rid, k, tok, av="av1"),
                    cmd(c.rid, max(0, k - 5), tok),
                    cmd(c.rid, k + 50, tok),
                    cmd(c.rid, -1, tok),
                    cmd(c.rid, k, tok, events=tuple("x" * 10_000 for _ in range(2))),
                ],
                300,
            )
            rows.append(c.finish())

        if want('flood: 50k malformed messages'):
            c = Case(tmp, "flood: 50k malformed messages", steps=1500)
            c.wait_steps(5)
            hostile(c, lambda k: [b"\xc1" * 64] * 500, 100)
            rows.append(c.finish())

        if want('SIGTERM mid-run'):
            c = Case(tmp, "SIGTERM mid-run", steps=100000)
            c.wait_steps(150)
            c.proc.send_signal(signal.SIGTERM)
            rows.append(c.finish())

        if want('SIGINT (Ctrl-C) mid-run'):
            c = Case(tmp, "SIGINT (Ctrl-C) mid-run", steps=100000)
            c.wait_steps(150)
            c.proc.send_signal(signal.SIGINT)
            rows.append(c.finish())

        if want('SUMO fails mid-run (an invalid vehicle departing at t=30 s)'):
            bad_routes = tmp / "bad.rou.xml"
            bad_routes.write_text(
                '<routes><vehicle id="late" depart="30" departLane="5"><route edges="e0 e1"/></vehicle></routes>\n'
            )
            sc = tmp / "sumo-fails.toml"
            sc.write_text('route_files = ["bad.rou.xml"]\n' + ROAD_2AV)
            c = Case(tmp, "SUMO fails mid-run (an invalid vehicle departing at t=30 s)", scenario=str(sc), steps=3000)
            rows.append(c.finish())

    print(
        "| fault | exit | status | steps | lost | fallback steps | hostile sent | seen | dropped | rejected "
        "| hostile applied | traceback | error |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    missed = []
    for r in rows:
        rej = ", ".join(f"{k} {v}" for k, v in r["rejected"].items()) or "0"
        name = r["fault"] if exercised(r) else f"{r['fault']} **NOT EXERCISED**"
        if not exercised(r):
            missed.append(r["fault"])
        print(
            f"| {name} | {r['exit']} | {r['status']} | {r['steps']} | {r['lost']} | {r['fallback']} | {r['sent']} | "
            f"{r['seen']} | {r['dropped']} | {rej} | {r['applied_hostile']} | {r['traceback']} | {r['error']} |"
        )
    if missed:
        print(f"faults.py: NOT EXERCISED: {'; '.join(missed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
