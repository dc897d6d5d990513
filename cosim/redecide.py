"""Re-make an AV's decisions from a recorded run's observations, and compare them with the recorded commands.

``cosim redecide RUN_DIR --av AV`` builds a fresh controller the way the run's controller process built it
(same registered factory, the seed of :func:`cosim.run.procs.controller_seed`), feeds it the
recorded observations for which the run's controller answered, in step order (``reset`` before the first),
and compares each re-made action with the command the controller sent: throttle, steer and plan, bit for bit.
With the run's own controller every decision must be reproduced (determinism); with ``--controller NAME``
it is an open-loop experiment: another controller on the recorded situations.

The controller's answers are the ``cmd`` records of ``bus.log`` (applied), the ``dropped`` ones (valid but
late: it decided, the simulator had moved on) and the ``out_of_range`` / ``oversized`` rejects (passed the
authority check: its own, but not applied); the steps without any are the ones it skipped (it fell behind)
or failed on, and are not fed. Steps outside ``first``..``last`` are fed but not compared.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from cosim.core.bus import Command, Observation, decode
from cosim.core.errors import BadMessage, FatalError, UserError
from cosim.recorder import complete_bus_log

OWN_REJECTS = ("out_of_range", "oversized")
"""Reject reasons of a payload that carried the AV's token: the controller's own command, not applied."""

Decision = tuple[float, float, tuple[tuple[float, float, float], ...], float]
"""``(throttle, steer, plan, plan_dt)``."""


@dataclass(frozen=True)
class Redecision:
    """One compared step: the recorded command and the re-made one."""

    step: int
    recorded: Decision
    remade: Decision
    kind: str
    """How the run recorded the command: ``cmd`` (applied), ``dropped`` (late) or a reject reason."""
    ms: float = field(default=0.0, compare=False)
    """Wall time of the re-made decision [ms] (this process, alone on its core unless the machine is busy)."""
    recorded_ms: float = field(default=0.0, compare=False)
    """The recorded command's ``compute_ms``: the same decision's time in the run."""

    @property
    def identical(self) -> bool:
        """Bit for bit (as on the wire: msgpack float64, so ``-0.0`` differs from ``0.0``)."""
        return _bits(self.recorded) == _bits(self.remade)


@dataclass(frozen=True)
class RunInfo:
    """What :func:`open_run` found in a run folder."""

    controller: str
    """The run's controller (``replay:NAME`` for a replayed run: ``NAME``)."""
    seed: int
    """Seed of the AV's controller process."""
    commands: dict[int, tuple[str, Command]]
    """The controller's answers by step: how recorded, and the command."""
    observations: dict[int, Observation]
    """The AV's recorded observations by step."""
    partial: int | None = None
    """The last complete step of a truncated ``bus.log`` (``--partial``); None for a complete one."""


def open_run(run_dir: Path, av: str, partial: bool = False) -> RunInfo:
    """Read ``config.json`` and the AV's records of ``bus.log``; :class:`UserError` for anything missing.

    A truncated or damaged ``bus.log`` is a UserError naming its last complete step, unless ``partial``:
    then only the steps up to it are used (:attr:`RunInfo.partial` says so).
    """
    run_dir = Path(run_dir)
    cfg_path, log_path = run_dir / "config.json", run_dir / "bus.log"
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run folder")
    if not cfg_path.is_file():
        raise UserError(f"{run_dir}: not a run folder (no config.json)")
    if not log_path.is_file():
        raise UserError(f"{log_path}: no such file (a run folder written by cosim run has one)")
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
        controller, run_seed = str(cfg["controller"]), int(cfg["seed"])
        av_ids = [str(a["id"]) for a in cfg["scenario"]["avs"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"{cfg_path}: not the config.json of a cosim run ({e!r})") from None
    if av not in av_ids:
        raise UserError(f"--av {av!r}: not an AV of {run_dir}; expected one of {', '.join(av_ids)}")
    commands: dict[int, tuple[str, Command]] = {}
    observations: dict[int, Observation] = {}
    scan = complete_bus_log(log_path, partial)
    cut = None if scan.complete() else scan.last_step
    try:
        for kind, step, _t, rec_av, note, payload in scan.records:
            if cut is not None and step > cut:
                break
            own = kind in ("cmd", "dropped") or kind == "rejected" and note in OWN_REJECTS
            if rec_av != av or not (own or kind == "obs"):
                continue
            try:
                msg = decode(payload, Observation if kind == "obs" else Command)
            except BadMessage:
                continue
            if kind == "obs":
                observations.setdefault(msg.step, msg)
            elif msg.av == av:
                commands.setdefault(msg.step, (note or kind, msg))
    except (OSError, ValueError, msgspec.DecodeError) as e:
        raise UserError(f"{log_path}: cannot read the recorded bus messages ({e})") from None
    if not commands:
        raise UserError(f"{log_path}: no command of {av}'s controller recorded (controller {controller!r})")
    missing = sorted(set(commands) - set(observations))
    if missing:
        raise UserError(f"{log_path}: commands of {av} for steps without a recorded observation: {missing[:5]}")
    from cosim.run.procs import controller_seed

    seed = controller_seed(run_seed, av_ids.index(av))
    return RunInfo(controller.removeprefix("replay:"), seed, commands, observations, cut)


def redecide(
    run_dir: Path, av: str, controller: str | None = None, first: int | None = None, last: int | None = None
) -> Iterator[Redecision]:
    """Re-make ``av``'s recorded decisions with a fresh controller; one :class:`Redecision` per compared step.

    ``controller`` defaults to the run's. Every recorded answer up to ``last`` is fed; only the steps in
    ``first``..``last`` (inclusive) are yielded. Bad input raises :class:`UserError` here, before any decision;
    a controller that raises on a step, :class:`FatalError`.
    """
    return _redecide(open_run(run_dir, av), controller, first, last)


def _redecide(run: RunInfo, controller: str | None, first: int | None, last: int | None) -> Iterator[Redecision]:
    from controllers.registry import check_spec, make_controller

    lo, hi = -1 if first is None else first, float("inf") if last is None else last
    steps = sorted(s for s in run.commands if s <= hi)
    if not any(s >= lo for s in steps):
        window = f"{'' if first is None else first}..{'' if last is None else last}"
        raise UserError(f"--first/--last {window}: no recorded command in these steps; "
                        f"expected steps within {min(run.commands)}..{max(run.commands)}")
    name = controller or run.controller
    check_spec(name, "--controller")
    ctrl = make_controller(name, run.seed)

    def feed() -> Iterator[Redecision]:
        for i, step in enumerate(steps):
            obs = run.observations[step]
            if i == 0:
                ctrl.reset(obs)
            t0 = time.perf_counter()
            try:
                a = ctrl.act(obs)
            except Exception as e:  # the run's controller answered this step: a re-made one must too
                raise FatalError(f"{name} failed on {obs.av} step {step}: {e!r}") from e
            ctrl.take_events()
            if step >= lo:
                kind, cmd = run.commands[step]
                yield Redecision(step, _decision(cmd.throttle, cmd.steer, cmd.plan, cmd.plan_dt),
                                 _decision(a.throttle, a.steer, a.plan, a.plan_dt), kind,
                                 (time.perf_counter() - t0) * 1e3, cmd.compute_ms)

    return feed()


def _bits(x: object) -> bytes:
    return msgspec.msgpack.encode(x)


def _decision(throttle: float, steer: float, plan: tuple, plan_dt: float) -> Decision:
    return float(throttle), float(steer), tuple(tuple(float(c) for c in p) for p in plan), float(plan_dt)


def main(args: argparse.Namespace) -> int:
    """``cosim redecide``: 0 when every decision is reproduced (or for another controller), 1 when not."""
    run = open_run(args.run_dir, args.av, getattr(args, "partial", False))
    if run.partial is not None:
        print(f"{args.av}: partial: bus.log is incomplete; re-deciding its steps up to {run.partial} only")
    decisions = _redecide(run, args.controller, args.first, args.last)
    experiment = (args.controller or run.controller) != run.controller
    if experiment:
        print(f"{args.av}: open-loop experiment: {args.controller} (seed {run.seed}) on the observations of a run "
              f"of {run.controller}; differences are expected")
    n = same = 0
    first_diff: int | None = None
    ms, recorded_ms = [], []
    for r in decisions:
        n += 1
        ms.append(r.ms)
        recorded_ms.append(r.recorded_ms)
        same += r.identical
        if not r.identical and first_diff is None:
            first_diff = r.step
        if args.print:
            verdict = "same" if r.identical else "DIFFERENT"
            if not r.identical and _bits(r.recorded[:2]) == _bits(r.remade[:2]):
                verdict += " plan"
            note = "" if r.kind == "cmd" else f" ({r.kind})"
            print(f"step {r.step:5d}  recorded {r.recorded[0]:+.6f} {r.recorded[1]:+.6f}  "
                  f"re-made {r.remade[0]:+.6f} {r.remade[1]:+.6f}  {verdict}{note}", flush=True)
    tail = "" if first_diff is None else f", first difference at step {first_diff}"
    # the decision's own cost (here, one process) beside what it took in the run (processes sharing cores),
    # both as summary.json's decision_ms computes them
    from cosim.run.summary import pct as _pct

    print(f"{args.av}: decision time p50 / p99: re-made here {_pct(ms, 50):.2f} / {_pct(ms, 99):.2f} ms, "
          f"in the run {_pct(recorded_ms, 50):.2f} / {_pct(recorded_ms, 99):.2f} ms")
    print(f"{args.av}: {n} decisions re-made, {same} identical to the recorded commands{tail}")
    return 0 if experiment or first_diff is None else 1
