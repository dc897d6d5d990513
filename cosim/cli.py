"""The ``cosim`` command: it only parses arguments and calls each subsystem's ``main(config) -> int``.

User mistakes (:class:`~cosim.core.errors.UserError`) print one line naming what is wrong and exit with 2,
without a traceback; internal failures print ``internal error`` with the exception and exit with 1
(``COSIM_TRACEBACK=1`` prints the traceback too). A reader of stdout that goes away (``| head``) ends
the command quietly with 141, as a Unix tool killed by SIGPIPE.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

from cosim.core import checks
from cosim.core.bus import add_bus_arguments, bus_config_from_args
from cosim.core.errors import FatalError, UserError
from cosim.study import add_study_commands
from cosim.viz.cli import add_commands as add_viz_commands


def _scenarios(args: argparse.Namespace) -> int:
    from cosim.scenario import builtin_scenarios, load

    for name, path in builtin_scenarios().items():
        s = load(path)
        print(f"{name:22s} {s.description}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from controllers.registry import spec_slug
    from cosim.run.config import RunConfig
    from cosim.run.session import main

    _check_controller(args.controller, sumo_ok=True)
    out = args.out or Path("runs") / f"{Path(args.scenario).stem}-{spec_slug(args.controller)}-s{args.seed}"
    return main(
        RunConfig(
            args.scenario,
            Path(out),
            args.controller,
            args.seed,
            args.steps,
            args.external,
            args.gui,
            args.deadline_ms,
            bus_config_from_args(args),
            run_id=args.run_id,
            fallback=args.fallback,
            force=args.force,
            plot=not args.no_plot,
            all_steps=args.all_steps,
        )
    )


def _replay(args: argparse.Namespace) -> int:
    from cosim.run.config import RunConfig
    from cosim.run.session import main

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run folder")
    if not (run_dir / "config.json").is_file():
        raise UserError(f"{run_dir}: not a run folder (no config.json)")
    if args.out.resolve() == run_dir.resolve():
        raise UserError(f"--out {args.out}: must differ from the recorded run folder")
    return main(RunConfig(str(run_dir), Path(args.out), gui=args.gui, replay_from=run_dir, force=args.force,
                          partial=args.partial))


def _redecide(args: argparse.Namespace) -> int:
    from cosim.redecide import main

    return main(args)


def _controller(args: argparse.Namespace) -> int:
    from controllers.process import ControllerProcessConfig, main

    _check_controller(args.controller)
    checks.key_chunk("--run", args.run)
    for av in args.av:
        checks.key_chunk("--av", av)
    checks.seed("--seed", args.seed)
    checks.positive("--wait-s", args.wait_s, "seconds")
    checks.non_negative("--spin-ms", args.spin_ms, "milliseconds")
    return main(
        ControllerProcessConfig(
            args.run,
            tuple(args.av),
            args.controller,
            args.seed,
            bus_config_from_args(args),
            args.token,
            args.wait_s,
            args.spin_ms / 1e3,
        )
    )


def _check_numbers(args: argparse.Namespace) -> None:
    """Every number flag finite (argparse's float takes 'nan' and 'inf')."""
    for key, v in vars(args).items():
        if isinstance(v, float) and not math.isfinite(v):
            raise checks.fail(f"--{key.replace('_', '-')}", v, "a finite number")


PREDICTOR_POSITIVE = ("episodes", "epochs", "hidden", "samples")
"""Integer flags of ``cosim predictor`` that must be positive."""


def _check_predictor(args: argparse.Namespace) -> None:
    """``cosim predictor``'s flags: seeds, counts, input files, and outputs that are never overwritten unasked."""
    if getattr(args, "command", None) != "predictor":
        return
    if getattr(args, "seed", None) is not None and args.seed < 0:
        raise checks.fail("--seed", args.seed, "a non-negative integer")
    for key in PREDICTOR_POSITIVE:
        if getattr(args, key, None) is not None:
            checks.positive_int(f"--{key}", getattr(args, key))
    if getattr(args, "sigma_max", None) is not None:
        checks.positive("--sigma-max", args.sigma_max, "a fraction of each half-range")
    for key in ("data", "model"):
        if getattr(args, key, None) is not None:
            checks.existing_file(f"--{key}", Path(getattr(args, key)))
    out = getattr(args, "out", None)
    if out is not None:
        if args.predictor_command == "evaluate":
            checks.new_folder("--out", Path(out), getattr(args, "force", False), ("metrics.json",))
        else:
            checks.writable_file("--out", Path(out), getattr(args, "force", False))


def _check_controller(name: str, sumo_ok: bool = False) -> None:
    from controllers.registry import check_spec

    check_spec(name, "--controller", ("sumo",) if sumo_ok else ())


def _controller_names() -> Callable[[str], str | None]:
    from controllers.registry import spec_problem

    return lambda spec: spec_problem(spec, ("sumo",))


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``cosim`` (for the command line ``argv``, default ``sys.argv[1:]``)."""
    p = argparse.ArgumentParser(prog="cosim", description="SUMO ⇄ zenoh ⇄ controller co-simulation")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.set_defaults(func=_scenarios)

    r = sub.add_parser("run", help="run a scenario end to end")
    r.add_argument("scenario", help="built-in scenario name (cosim scenarios) or a TOML file")
    r.add_argument(
        "--controller",
        default="aif",
        help="controller of every AV: aif (default, the paper's active inference), mpc, reference, or "
        "'sumo': SUMO's own driver model, no controller processes",
    )
    r.add_argument("--seed", type=int, default=None, help="overrides the scenario's seed")
    r.add_argument("--out", type=Path, default=None, help="run folder (default runs/SCENARIO-CONTROLLER-sSEED)")
    r.add_argument("--steps", type=int, default=None, help="overrides the scenario's time limit [steps]")
    r.add_argument("--external", action="store_true", help="print the controller commands and wait for them")
    r.add_argument("--gui", action="store_true", help="TraCI + sumo-gui instead of in-process libsumo")
    r.add_argument("--deadline-ms", type=float, default=250.0, help="per-step command deadline [ms] (default 250)")
    r.add_argument("--run-id", default=None, help="bus run id: letters, digits, '_', '.', '-' (default: random)")
    r.add_argument("--force", action="store_true", help="replace an earlier run in --out")
    r.add_argument("--no-plot", action="store_true",
                   help="skip trajectories.png (about a third of a short run's CPU); cosim plot RUN draws it later")
    r.add_argument("--all-steps", action="store_true",
                   help="run all --steps even when every AV is at its goal (AVs leave at their road's end): "
                        "fixed-length runs whose traffic compares across controllers")
    r.add_argument(
        "--fallback",
        choices=["brake", "sumo"],
        default="brake",
        help="when a command is late or missing: brake to a stop (default), or let SUMO's driver model drive",
    )
    add_bus_arguments(r)
    r.set_defaults(func=_run)

    rp = sub.add_parser("replay", help="re-run a recorded run from its bus.log, without controllers")
    rp.add_argument("run_dir", type=Path, help="a run folder written by cosim run")
    rp.add_argument("--out", type=Path, required=True, help="folder for the replayed run")
    rp.add_argument("--gui", action="store_true", help="show the replay in sumo-gui (TraCI) instead of libsumo")
    rp.add_argument("--force", action="store_true", help="replace an earlier run in --out")
    rp.add_argument("--partial", action="store_true",
                    help="a truncated bus.log: replay its complete steps (said in summary.json) instead of stopping")
    rp.set_defaults(func=_replay)

    rd = sub.add_parser("redecide", help="re-make an AV's decisions from a run's observations and compare them")
    rd.add_argument("run_dir", type=Path, help="a run folder written by cosim run")
    rd.add_argument("--av", required=True, help="AV id (in the run's scenario)")
    rd.add_argument(
        "--controller",
        default=None,
        help="controller to re-decide with (default: the run's, with its seed: must reproduce every command; "
        "another one is an open-loop experiment)",
    )
    rd.add_argument("--first", type=int, default=None, help="compare from this step on (earlier ones are still fed)")
    rd.add_argument("--last", type=int, default=None, help="compare up to this step (inclusive)")
    rd.add_argument("--print", action="store_true", help="one line per compared step")
    rd.add_argument("--partial", action="store_true",
                    help="a truncated bus.log: re-decide its complete steps instead of stopping")
    rd.set_defaults(func=_redecide)

    add_viz_commands(sub)  # plot, render, export

    c = sub.add_parser("controller", help="start one controller process")
    c.add_argument("--run", required=True, help="run id printed by cosim run")
    c.add_argument("--av", action="append", required=True, help="AV id to drive (repeat for several)")
    c.add_argument("--controller", default="reference", help="controller name")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--token",
        default=os.environ.get("COSIM_TOKEN", ""),
        help="authority token the simulator handed out for this AV (default: $COSIM_TOKEN)",
    )
    c.add_argument("--wait-s", type=float, default=120.0, help="give up if no simulator appears [s]")
    c.add_argument("--spin-ms", type=float, default=3.0, help="busy-poll this long after a command [ms]")
    add_bus_arguments(c)
    c.set_defaults(func=_controller)

    add_study_commands(sub, _controller_names)  # study, report
    if importlib.util.find_spec("torch") is None:
        return p
    pr = sub.add_parser("predictor", help="collect data, train and evaluate the motion predictor")
    # its sub-commands import torch (seconds): only for a command line that names them, not for every
    # simulator and controller process
    if "predictor" in (sys.argv[1:] if argv is None else argv):
        from controllers.predictor.cli import add_predictor_commands

        psub = pr.add_subparsers(dest="predictor_command", required=True)
        add_predictor_commands(psub)
        for name in ("collect", "train", "evaluate"):
            if name in psub.choices:
                psub.choices[name].add_argument("--force", action="store_true", help="replace an existing --out")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cosim``; returns the exit code."""
    args = build_parser(argv).parse_args(argv)
    try:
        _check_numbers(args)
        _check_predictor(args)
        code = int(args.func(args))
        sys.stdout.flush()  # a closed pipe shows here, inside the handlers below
        return code
    except BrokenPipeError:
        # the reader of stdout has gone (`cosim report DIR | head`): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except UserError as e:
        print(f"cosim: error: {e}", file=sys.stderr)
        return 2
    except FatalError as e:
        print(f"cosim: fatal: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # a bug, not the user's mistake
        print(f"cosim: internal error: {e!r}", file=sys.stderr)
        if os.environ.get("COSIM_TRACEBACK"):
            traceback.print_exc()
        return 1
