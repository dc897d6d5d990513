"""VFE study (issue 22): seeded `cosim run` episodes over plant-mismatch levels × controllers × scenarios.

    python bench/vfe_study.py --out /tmp/vfe-study                                  # defaults, 10 seeds
    python bench/vfe_study.py --seeds 50 --controllers aif aif:vfe=off --out runs/vfe
    python bench/vfe_study.py --levels nominal steer_gain=0.6,throttle_gain=0.7 --scenarios parking-6x4
    python bench/vfe_study.py --report /tmp/vfe-study                               # table from finished runs
    python bench/vfe_study.py --study runs/mismatch                                 # a cosim study's folder
    python bench/vfe_study.py --plot RUN_DIR                                        # RUN_DIR/vfe.png
    python bench/vfe_study.py --z2 RUN_DIR                                          # the monitor's view

A level is ``nominal`` or comma-separated ``[plant]`` fields (``steer_gain=0.6,throttle_gain=0.7``); each
(scenario, level) is the built-in scenario file with that ``[plant]`` table appended, written into the
output folder. Controllers are passed to ``cosim run --controller`` as given, variants included. Each
episode is one real run (libsumo, zenoh, a controller process per AV), one after another; an episode
whose summary.json exists is not run again, so the command resumes.

Per cell: AV success (AVs at their goal / AVs), episodes with a contact, fallback steps (a missed
deadline: the plant brakes while the controller's monitor assumes its command), AV runs with a
``vfe_trigger``, and for those the sim time from the first trigger to the first ``vfe_refined`` whose gain estimates are
both within 10 % of the plant's true gains (median, and how many within 5 s).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCENARIOS = ("parking-6x4", "parking-10x6", "unmarked-road")
CONTROLLERS = ("aif", "aif:vfe=off", "aif:refine_predictor=on", "mpc")
LEVELS = ("nominal", "steer_gain=0.6,throttle_gain=0.7")
TOLERANCE = 0.10
"""Relative error at which a gain estimate counts as found [-]."""
TARGET_S = 5.0
"""Time from the first trigger within which the estimates should be found [s]."""


def level_table(level: str) -> dict[str, float]:
    """The ``[plant]`` fields of a level spec (``nominal``: none)."""
    if level == "nominal":
        return {}
    out = {}
    for part in level.split(","):
        key, sep, value = part.partition("=")
        if not sep:
            raise SystemExit(f"--levels {level!r}: expected 'nominal' or field=value[,field=value]")
        out[key.strip()] = int(value) if key.strip() == "delay_steps" else float(value)
    return out


def slug(text: str) -> str:
    """A folder name for a level or controller spec (no ',' for SUMO, no '/' or ':')."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", text.replace("=", "-")).strip("_")


def scenario_file(out: Path, scenario: str, level: str) -> Path:
    """The built-in scenario with the level's ``[plant]`` table appended (written once)."""
    from cosim.scenario import resolve

    f = out / "scenarios" / f"{scenario}--{slug(level)}.toml"
    if not f.exists():
        text = resolve(scenario).read_text(encoding="utf-8")
        table = level_table(level)
        if table:
            text += "\n[plant]\n" + "".join(f"{k} = {v!r}\n" for k, v in table.items())
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text, encoding="utf-8")
    return f


def run_dir(out: Path, scenario: str, level: str, controller: str, seed: int) -> Path:
    """Where one episode's run folder is."""
    return out / scenario / slug(level) / slug(controller) / f"s{seed}"


def run_episode(out: Path, scenario: str, level: str, controller: str, seed: int, steps: int | None) -> bool:
    """Run one episode unless its summary exists; whether a summary is there afterwards."""
    d = run_dir(out, scenario, level, controller, seed)
    if (d / "summary.json").exists():
        return True
    argv = [sys.executable, "-m", "cosim", "run", str(scenario_file(out, scenario, level)), "--controller",
            controller, "--seed", str(seed), "--out", str(d)]
    if steps is not None:
        argv += ["--steps", str(steps)]
    r = subprocess.run(argv, capture_output=True, text=True)
    if r.returncode != 0 or not (d / "summary.json").exists():
        print(f"  {d}: exit {r.returncode}: {r.stderr.strip()[-300:]}", file=sys.stderr)
        return False
    return True


def true_gains(config: dict, av: str) -> np.ndarray:
    """The plant's ``[throttle_gain, steer_gain]`` for one AV of a run (its config.json)."""
    scen = config["scenario"]
    plant = next((a["plant"] for a in scen["avs"] if a["id"] == av and a.get("plant")), None) or scen["plant"]
    return np.array([plant["throttle_gain"], plant["steer_gain"]])


def vfe_events(run: Path) -> list[dict]:
    """The ``vfe_trigger`` / ``vfe_refined`` controller events of a run, with ``av`` and sim time ``t`` [s]."""
    out = []
    for line in (run / "events.jsonl").read_text(encoding="utf-8").splitlines():
        e = json.loads(line)
        d = e.get("detail")
        if e.get("event") == "controller_event" and isinstance(d, dict) and d.get("kind") in ("vfe_trigger",
                                                                                                "vfe_refined"):
            out.append({**d, "av": e["av"], "t": e["t"]})
    return out


def time_to_estimate(events: list[dict], truth: np.ndarray, tol: float = TOLERANCE) -> float | None:
    """Sim time [s] from one AV's first trigger to its first refinement with both gains within ``tol``."""
    trig = next((e["t"] for e in events if e["kind"] == "vfe_trigger"), None)
    if trig is None:
        return None
    for e in events:
        if e["kind"] == "vfe_refined" and e["t"] >= trig and np.all(np.abs(np.array(e["gains"]) - truth)
                                                                    <= tol * truth):
            return e["t"] - trig
    return None


def cell(out: Path, scenario: str, level: str, controller: str, seeds: list[int]) -> dict | None:
    """Aggregate the finished episodes of one (scenario, level, controller)."""
    return aggregate([run_dir(out, scenario, level, controller, seed) for seed in seeds], scenario, level,
                     controller)


def level_of(config: dict) -> str:
    """A run's plant mismatch as a level spec (``nominal`` or the fields off their defaults)."""
    from cosim.core.mismatch import MISMATCH_FIELDS, Mismatch

    plant, d = config["scenario"]["plant"], Mismatch()
    return ",".join(f"{k}={plant[k]:g}" for k in MISMATCH_FIELDS if plant[k] != getattr(d, k)) or "nominal"


def study_cells(folder: Path) -> list[dict]:
    """The table of a ``cosim study`` folder (``CELL/sSEED`` run folders), one row per (scenario, plant,
    controller), in the order the cells' folders sort; the scenario is the variant's name before ``-plant-``.

    Only seeds every cell has finished count, so that a study stopped early compares the same starts.
    """
    runs: dict[tuple[str, str, str], dict[int, Path]] = {}
    for summary in sorted(folder.glob("*/s*/summary.json")):
        d = summary.parent
        try:
            config = json.loads((d / "config.json").read_text(encoding="utf-8"))
            if json.loads(summary.read_text(encoding="utf-8")).get("interrupted"):
                continue
        except (OSError, ValueError):
            continue
        key = (config["scenario"]["name"].split("-plant-")[0], level_of(config), config["controller"])
        runs.setdefault(key, {})[int(config["seed"])] = d
    common = set.intersection(*(set(v) for v in runs.values())) if runs else set()
    return [r for key, v in sorted(runs.items())
            if (r := aggregate([v[s] for s in sorted(common)], *key)) is not None]


def aggregate(dirs: list[Path], scenario: str, level: str, controller: str) -> dict | None:
    """Aggregate finished run folders of one (scenario, level, controller)."""
    avs = reached = contact_eps = eps = triggered = fallback = 0
    clean = 0
    found: list[float] = []
    for d in dirs:
        try:
            s = json.loads((d / "summary.json").read_text(encoding="utf-8"))
            config = json.loads((d / "config.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if s.get("interrupted") or "avs" not in s:
            continue
        eps += 1
        contact_eps += s["collisions"] > 0
        clean += sum(bool(a["reached"]) and s["collisions"] == 0 for a in s["avs"])
        fallback += s["fallback_steps"]
        ev = vfe_events(d)
        for a in s["avs"]:
            avs += 1
            reached += bool(a["reached"])
            mine = [e for e in ev if e["av"] == a["id"]]
            if any(e["kind"] == "vfe_trigger" for e in mine):
                triggered += 1
                t = time_to_estimate(mine, true_gains(config, a["id"]))
                if t is not None:
                    found.append(t)
    if not eps:
        return None
    return {"scenario": scenario, "level": level, "controller": controller, "episodes": eps, "avs": avs,
            "success": reached / avs, "contact_episodes": contact_eps, "reached": reached,
            "reached_in_clean_episodes": clean,
            "fallback_steps": fallback, "triggered": triggered,
            "found": len(found), "within_target": sum(t <= TARGET_S for t in found),
            "median_time_to_estimate_s": float(np.median(found)) if found else None}


def markdown(rows: list[dict]) -> str:
    """The study table, one row per cell."""
    from cosim.study.report import wilson

    lines = ["| scenario | plant | controller | episodes | AV success [95 % CI] | parked in a contact-free episode "
             "| contact episodes | AV runs triggered "
             f"| estimate within {TOLERANCE:.0%} (of triggered) | median time to it [s] | within {TARGET_S:g} s "
             "| fallback steps |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        med = "—" if r["median_time_to_estimate_s"] is None else f"{r['median_time_to_estimate_s']:.1f}"
        lo, hi = wilson(r["reached"], r["avs"])
        lines.append(f"| {r['scenario']} | {r['level']} | {r['controller']} | {r['episodes']} "
                     f"| {100 * r['success']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] ({r['avs']} AVs) "
                     f"| {100 * r['reached_in_clean_episodes'] / r['avs']:.0f} % | {r['contact_episodes']} "
                     f"| {r['triggered']}/{r['avs']} | {r['found']}/{r['triggered']} | {med} "
                     f"| {r['within_target']}/{r['triggered']} | {r['fallback_steps']} |")
    return "\n".join(lines)


def plot(run: Path) -> Path:
    """Draw each AV's estimated gains (``vfe_refined`` events) over sim time against the plant's true gains.

    Triggers are dotted vertical lines. Saved as ``RUN/vfe.png``; returns its path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = json.loads((run / "config.json").read_text(encoding="utf-8"))
    ev = vfe_events(run)
    ids = [a["id"] for a in config["scenario"]["avs"]]
    try:
        t_end = float(json.loads((run / "summary.json").read_text(encoding="utf-8"))["sim_time_s"])
    except (OSError, ValueError, KeyError):
        t_end = max((e["t"] for e in ev), default=0.0)
    fig, axes = plt.subplots(len(ids), 1, figsize=(7, 2.6 * len(ids)), squeeze=False, sharex=True)
    for ax, av in zip(axes[:, 0], ids, strict=True):
        truth = true_gains(config, av)
        mine = [e for e in ev if e["av"] == av]
        ref = [e for e in mine if e["kind"] == "vfe_refined"]
        # the throttle drawn wider underneath, so that equal gains show both
        for j, (name, colour, lw) in enumerate((("throttle gain", "tab:blue", 3.0), ("steer gain", "tab:orange", 1.2))):
            ax.axhline(truth[j], color=colour, ls="--", lw=1, label=f"{name}: plant {truth[j]:g}")
            ax.axhspan(truth[j] * (1 - TOLERANCE), truth[j] * (1 + TOLERANCE), color=colour, alpha=0.08)
            ts = [0.0] + [e["t"] for e in ref] + [max(t_end, *(e["t"] for e in ref), 0.0)]
            gs = [1.0] + [e["gains"][j] for e in ref]
            ax.step(ts, [*gs, gs[-1]], where="post", color=colour, lw=lw, label=f"{name}: estimate")
            ax.plot(ts[:-1], gs, "o", color=colour, ms=3)
        for e in mine:
            if e["kind"] == "vfe_trigger":
                ax.axvline(e["t"], color="grey", ls=":", lw=1)
        ax.set_ylabel(f"{av} gain [-]")
        ax.set_title(f"{av}: {sum(e['kind'] == 'vfe_trigger' for e in mine)} triggers, {len(ref)} refinements",
                     fontsize=9)
        ax.legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("sim time [s] (dotted: vfe_trigger)")
    fig.tight_layout()
    path = run / "vfe.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def windowed_z2(run: Path, noise_std: np.ndarray | None = None) -> dict[str, dict[str, float]]:
    """Per AV of a recorded run: the VFE monitor's z² of every recorded transition under the nominal model.

    The transitions are ``bus.log``'s observations and applied commands; ``noise_std`` defaults to the
    shipped predictor's trained σ, the monitor's σ before any refinement. Returns the mean z² and the
    largest mean over the monitor's window (it triggers above its threshold).
    """
    from controllers.aif.vfe import VFEConfig, VFEMonitor
    from cosim.core import bus
    from cosim.core.dynamics import VehicleParams
    from cosim.recorder import read_bus_log
    from cosim.scenario import parse, tomllib

    if noise_std is None:
        from controllers.predictor import load_predictor

        noise_std = np.asarray(load_predictor().state_noise_std.detach().numpy(), dtype=float)
    config = json.loads((run / "config.json").read_text(encoding="utf-8"))
    scen = parse(tomllib.loads(config["scenario_toml"]), config["scenario"]["source"])
    obs, cmd = {}, {}
    for kind, *_, payload in read_bus_log(run / "bus.log"):
        if kind == "obs":
            o = bus.decode(payload, bus.Observation)
            obs[o.av, o.step] = o
        elif kind == "cmd":
            c = bus.decode(payload, bus.Command)
            cmd[c.av, c.step] = c
    cfg = VFEConfig()
    mon = VFEMonitor(noise_std, cfg)
    p: VehicleParams = scen.vehicle
    out = {}
    for av in [a.id for a in scen.avs]:
        z2 = [mon.standardized_error(np.array(obs[av, k].ego), np.array([cmd[av, k].throttle, cmd[av, k].steer]),
                                     np.array(obs[av, k + 1].ego), p, scen.step_length)
              for k in sorted(k for a, k in obs if a == av) if (av, k) in cmd and (av, k + 1) in obs]
        w = np.convolve(z2, np.ones(cfg.window) / cfg.window, "valid") if len(z2) >= cfg.window else np.zeros(1)
        out[av] = {"transitions": len(z2), "mean_z2": float(np.mean(z2)) if z2 else 0.0,
                   "max_windowed_z2": float(w.max()), "threshold": cfg.threshold}
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the study (or report, or plot one run); prints the table and writes ``OUT/results.json``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeded episodes per cell (seeds FIRST..FIRST+N-1)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS),
                    help="cosim run --controller values, variants included")
    ap.add_argument("--levels", nargs="+", default=list(LEVELS), help="'nominal' or field=value[,field=value]")
    ap.add_argument("--steps", type=int, default=None, help="passed to cosim run (default: the scenario's)")
    ap.add_argument("--out", type=Path, default=Path("runs/vfe"))
    ap.add_argument("--report", type=Path, default=None, help="only summarise the runs in this folder")
    ap.add_argument("--study", type=Path, default=None, metavar="DIR",
                    help="summarise a cosim study folder (e.g. of studies/mismatch.toml) and stop")
    ap.add_argument("--plot", type=Path, default=None, metavar="RUN_DIR", help="draw RUN_DIR/vfe.png and stop")
    ap.add_argument("--z2", type=Path, default=None, metavar="RUN_DIR",
                    help="print the VFE monitor's z² of RUN_DIR's transitions under the trained noise and stop")
    args = ap.parse_args(argv)
    if args.z2 is not None:
        print(json.dumps(windowed_z2(args.z2), indent=1))
        return 0
    if args.plot is not None:
        print(plot(args.plot))
        return 0
    if args.study is not None:
        rows = study_cells(args.study)
        (args.study / "vfe_results.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
        print(markdown(rows))
        return 0
    for level in args.levels:
        level_table(level)
    out = args.report or args.out
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.report is None:
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        for seed in seeds:  # seed by seed: a study stopped early is still balanced
            for scenario in args.scenarios:
                for level in args.levels:
                    for controller in args.controllers:
                        ok = run_episode(out, scenario, level, controller, seed, args.steps)
                        print(f"{scenario} {level} {controller} seed {seed}: {'done' if ok else 'failed'} "
                              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    rows = [r for sc in args.scenarios for lv in args.levels for c in args.controllers
            if (r := cell(out, sc, lv, c, seeds)) is not None]
    (out / "results.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
