"""`cosim redecide` on a real `cosim run` (libsumo, zenoh, one aif controller process per AV): a fresh controller
fed the recorded observations reproduces every recorded command bit for bit; bad input is one line, exit code 2."""

import math
import re
import shutil
import subprocess
import sys
import zlib
from collections import Counter

import msgspec
import numpy as np
import pytest

pytest.importorskip("torch")

from cosim import cli  # noqa: E402
from cosim.core.bus import Command, decode, encode  # noqa: E402
from cosim.recorder import BUS_LOG_MAGIC, read_bus_log  # noqa: E402
from cosim.redecide import redecide  # noqa: E402


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("redecide") / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", "parking-6x4", "--controller", "aif", "--seed", "3",
                        "--steps", "60", "--out", str(out), "--deadline-ms", "2000"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    return out


def cosim(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "cosim", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def command_steps(run_dir, av):
    """Steps of the AV's recorded commands (applied or late), from bus.log."""
    kinds = Counter()
    steps = []
    for kind, _, _, rec_av, _, payload in read_bus_log(run_dir / "bus.log"):
        if rec_av == av and kind in ("cmd", "dropped", "rejected"):
            kinds[kind] += 1
            if kind != "rejected":
                steps.append(decode(payload, Command).step)
    return sorted(steps), kinds


@pytest.mark.slow
@pytest.mark.parametrize("av", ["av0", "av1"])
def test_the_run_controller_reproduces_every_recorded_command(run_dir, av):
    steps, kinds = command_steps(run_dir, av)
    assert kinds == {"cmd": len(steps)} and len(steps) > 20  # 2 s deadline: nothing late, nothing rejected
    r = cosim("redecide", run_dir, "--av", av)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.splitlines()[-1] == f"{av}: {len(steps)} decisions re-made, {len(steps)} identical to the " \
                                        "recorded commands"
    # the decisions' cost re-made here beside their compute_ms in the run (the commands' median)
    timing = r.stdout.splitlines()[-2]
    here, run = (part.split(" ms")[0].split(" / ") for part in timing.split("re-made here ")[1].split(", in the run "))
    recorded = sorted(decode(p, Command).compute_ms for k, _, _, a, _, p in read_bus_log(run_dir / "bus.log")
                      if a == av and k == "cmd")
    assert 0 < float(here[0]) <= float(here[1]) and float(run[0]) == pytest.approx(np.median(recorded), abs=0.01)


@pytest.mark.slow
def test_the_function_compares_only_the_window_but_feeds_the_history(run_dir):
    steps, _ = command_steps(run_dir, "av0")
    full = list(redecide(run_dir, "av0"))
    assert [d.step for d in full] == steps
    assert all(d.identical for d in full)
    assert all(d.kind == "cmd" and d.recorded == d.remade for d in full)
    assert any(d.recorded[2] for d in full)  # the plans are compared too, not only throttle and steer
    window = list(redecide(run_dir, "av0", first=10, last=20))
    assert [d.step for d in window] == [s for s in steps if 10 <= s <= 20]
    assert window == [d for d in full if 10 <= d.step <= 20]  # the steps before 10 were fed: same decisions


@pytest.mark.slow
def test_another_controller_is_an_experiment(run_dir):
    steps, _ = command_steps(run_dir, "av0")
    r = cosim("redecide", run_dir, "--av", "av0", "--controller", "reference", "--print", "--first", 5, "--last", 15)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert "open-loop experiment" in lines[0] and "reference" in lines[0]
    compared = [s for s in steps if 5 <= s <= 15]
    printed = [ln for ln in lines if ln.startswith("step ")]
    assert [int(ln.split()[1]) for ln in printed] == compared
    assert any(ln.endswith("DIFFERENT") for ln in printed)
    assert re.fullmatch(rf"av0: {len(compared)} decisions re-made, \d+ identical to the recorded commands, "
                        rf"first difference at step \d+", lines[-1])


@pytest.mark.slow
def test_a_command_one_ulp_off_is_a_determinism_failure(run_dir, tmp_path):
    # the run's own controller, one recorded throttle moved by one ulp: exit code 1 and the step named
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(run_dir / "config.json", bad / "config.json")
    with open(bad / "bus.log", "wb") as f:
        f.write(BUS_LOG_MAGIC)
        for kind, step, t, av, note, payload in read_bus_log(run_dir / "bus.log"):
            if kind == "cmd" and av == "av0" and step == 8:
                cmd = decode(payload, Command)
                payload = encode(msgspec.structs.replace(cmd, throttle=math.nextafter(cmd.throttle, math.inf)))
            rec = msgspec.msgpack.encode((kind, step, t, av, note, payload))
            f.write(len(rec).to_bytes(4, "little") + zlib.crc32(rec).to_bytes(4, "little") + rec)
    r = cosim("redecide", bad, "--av", "av0", "--print", "--last", 9)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "DIFFERENT" in [ln for ln in r.stdout.splitlines() if ln.startswith("step     8")][0]
    assert r.stdout.splitlines()[-1].endswith(", first difference at step 8")


@pytest.mark.slow
@pytest.mark.parametrize("case", ["no config.json", "unknown AV"])
def test_bad_input_is_one_line_and_exit_code_2(run_dir, tmp_path, case):
    args, named = {
        "no config.json": ((tmp_path, "--av", "av0"), [str(tmp_path), "config.json"]),
        "unknown AV": ((run_dir, "--av", "av7"), ["'av7'", "av0, av1"]),
    }[case]
    r = cosim("redecide", *args, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("cosim: error: "), r.stderr
    assert "Traceback" not in r.stderr and all(n in r.stderr for n in named), r.stderr


@pytest.mark.slow
def test_more_bad_input_in_process(run_dir, tmp_path, capsys):
    steps, _ = command_steps(run_dir, "av0")
    no_log = tmp_path / "no-log"
    no_log.mkdir()
    shutil.copy(run_dir / "config.json", no_log / "config.json")
    cases = [
        ((no_log, "--av", "av0"), [str(no_log / "bus.log")]),
        ((run_dir, "--av", "av0", "--controller", "nope"), ["'nope'", "reference"]),
        ((run_dir, "--av", "av0", "--first", 900), ["900", f"{steps[0]}..{steps[-1]}"]),
    ]
    for args, named in cases:
        assert cli.main(["redecide", *map(str, args)]) == 2, args
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and err.startswith("cosim: error: ") and all(n in err for n in named), err
