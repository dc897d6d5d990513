"""A corpus of bad input for every entry point: each is one line naming the problem, exit code 2, no
traceback, and no earlier run touched.

Most cases go through ``cosim.cli.main`` in this process (the same code path as the command, without a
new interpreter per case); a group runs as real ``cosim`` subprocesses, one per entry point.
"""

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from cosim import cli

LOT = 'network = "parking-6x4"\n[[av]]\nid = "av0"\ngoal = "B1"\n[[av]]\nid = "av1"\ngoal = "T2"\n'
ROAD = 'network = "unmarked-road"\n[[av]]\nid = "av0"\ngoal = "exit"\n'


def av(i, goal, start=""):
    return f'[[av]]\nid = "av{i}"\ngoal = "{goal}"\n{start}'


# (case id, scenario text, words the message must contain)
SCENARIOS = [
    ("parked truck in a lot spot", LOT + '[[parked]]\nspot = "B0"\ntype = "truck"\n', ["parked[0].type", "fit"]),
    ("parked unknown type", LOT + '[[parked]]\nspot = "B0"\ntype = "boat"\n', ["parked[0].type", "boat"]),
    ("parked in a goal spot", LOT + '[[parked]]\nspot = "B1"\n', ["parked[0].spot", "B1"]),
    ("parked twice in one spot", LOT + '[[parked]]\nspot = "B0"\n[[parked]]\nspot = "B0"\n', ["parked[1].spot"]),
    ("parked on a road without shoulder places", ROAD + '[[parked]]\nspot = "P0"\n', ["parked[0].spot", "P0"]),
    ("flow end before begin", ROAD + '[[flow]]\ntype = "car"\nroute = "east"\nvehs_per_hour = 100\n'
     'begin = 50.0\nend = 10.0\n', ["flow[0].end", "after begin"]),
    ("flow negative begin", ROAD + '[[flow]]\ntype = "car"\nroute = "east"\nvehs_per_hour = 100\nbegin = -1.0\n',
     ["flow[0].begin"]),
    ("flow zero demand", ROAD + '[[flow]]\ntype = "car"\nroute = "east"\nvehs_per_hour = 0\n',
     ["flow[0].vehs_per_hour", "a positive number"]),
    ("flow unknown route", ROAD + '[[flow]]\ntype = "car"\nroute = "north"\nvehs_per_hour = 100\n',
     ["flow[0].route", "north"]),
    ("flow park_s off a visiting route", ROAD + '[[flow]]\ntype = "car"\nroute = "east"\nvehs_per_hour = 100\n'
     'park_s = 30.0\n', ["flow[0].park_s"]),
    ("same goal twice", 'network = "parking-6x4"\n' + av(0, "B1") + av(1, "B1"), ["av[1].goal", "av[0].goal"]),
    ("more AVs than free spots", 'network = "parking-6x4"\n' + "".join(av(i, f"B{i}") for i in range(7)),
     ["'av'", "at most 6"]),
    ("goal not a spot", 'network = "parking-6x4"\n' + av(0, "Z9"), ["av[0].goal", "Z9"]),
    ("goal on a road not exit", 'network = "unmarked-road"\n' + av(0, "B1"), ["av[0].goal", "exit"]),
    ("start outside the lot", 'network = "parking-6x4"\n' + av(0, "B1", "start = { x = 500.0, y = 9.5, h = 0.0 }\n"),
     ["av[0].start", "drivable area"]),
    ("starts overlapping", 'network = "parking-6x4"\n' + av(0, "B1", "start = { x = 8.0, y = 9.5, h = 0.0 }\n")
     + av(1, "T2", "start = { x = 9.0, y = 9.5, h = 0.0 }\n"), ["av[1].start", "av[0]"]),
    ("start on a parked car", 'network = "parking-6x4"\n[[parked]]\nspot = "B0"\n'
     + av(0, "B1", "start = { x = 7.5, y = 2.75, h = -1.57 }\n"), ["av[0].start"]),
    ("seed negative", 'seed = -1\n' + LOT, ["'seed'", "-1"]),
    ("seed beyond SUMO's range", f'seed = {2**31}\n' + LOT, ["'seed'", str(2**31)]),
    ("steps zero", 'steps = 0\n' + LOT, ["'steps'", "a positive integer"]),
    ("step length nan", 'step_length = nan\n' + LOT, ["'step_length'", "nan"]),
    ("vehicle length inf", LOT + '[vehicle]\nlength = inf\n', ["vehicle.length", "inf"]),
    ("process noise nan", 'process_noise = [0.0, 0.0, nan, 0.0, 0.0]\n' + LOT, ["process_noise"]),
    ("start speed nan", 'network = "parking-6x4"\n'
     + av(0, "B1", "start = { x = 8.0, y = 9.5, h = 0.0, speed = nan }\n"), ["av[0].start.speed"]),
    ("av id with a slash", 'network = "parking-6x4"\n' + av(0, "B1").replace('"av0"', '"a/b"'), ["av[0].id", "a/b"]),
    ("av id with a space", 'network = "parking-6x4"\n' + av(0, "B1").replace('"av0"', '"a b"'), ["av[0].id"]),
    ("unknown field", 'speed = 3\n' + LOT, ["unknown field 'speed'"]),
    ("unknown network", 'network = "atlantis"\n' + av(0, "exit"), ["'network'", "atlantis"]),
    ("not TOML", 'network = \n', ["not valid TOML"]),
]

# (case id, argv after "cosim" with {scen}, {earlier}, {tmp}; words the message must contain)
FLAGS = [
    ("seed -1", ["run", "parking-6x4", "--seed", "-1"], ["--seed", "-1", "0..2147483647"]),
    ("seed huge", ["run", "parking-6x4", "--seed", "99999999999999999999"], ["--seed", "99999999999999999999"]),
    ("deadline nan", ["run", "parking-6x4", "--deadline-ms", "nan"], ["--deadline-ms", "nan", "finite"]),
    ("deadline inf", ["run", "parking-6x4", "--deadline-ms", "inf"], ["--deadline-ms", "inf"]),
    ("deadline zero", ["run", "parking-6x4", "--deadline-ms", "0"], ["--deadline-ms", "positive"]),
    ("steps zero", ["run", "parking-6x4", "--steps", "0"], ["--steps", "positive integer"]),
    ("steps negative", ["run", "parking-6x4", "--steps", "-3"], ["--steps", "-3"]),
    ("run id with key characters", ["run", "parking-6x4", "--run-id", "a/b*"], ["--run-id", "a/b*"]),
    ("run id empty", ["run", "parking-6x4", "--run-id", ""], ["--run-id"]),
    ("unknown controller", ["run", "parking-6x4", "--controller", "nope"], ["--controller", "nope", "fault injection"]),
    ("scenario is a folder", ["run", "{tmp}"], ["a folder", "scenario TOML file"]),
    ("scenario missing", ["run", "{tmp}/none.toml"], ["none.toml", "no such scenario file"]),
    ("out is an existing file", ["run", "parking-6x4", "--out", "{tmp}/afile"], ["--out", "afile", "existing file"]),
    ("out inside a file", ["run", "parking-6x4", "--out", "{tmp}/afile/run"], ["--out", "afile", "is a file"]),
    ("out is an earlier run", ["run", "parking-6x4", "--out", "{earlier}"], ["--out", "earlier run", "--force"]),
    ("out is a folder with other files", ["run", "parking-6x4", "--out", "{tmp}/notes"], ["--out", "not empty"]),
    ("out with a comma", ["run", "parking-6x4", "--out", "{tmp}/a,b"], ["--out", "','"]),
    ("out on a read-only file system", ["run", "parking-6x4", "--controller", "sumo", "--out", "/proc/cosim-ro"],
     ["--out", "/proc/cosim-ro"]),
    ("replay of a folder that is no run", ["replay", "{tmp}/notes", "--out", "{tmp}/rp"], ["not a run folder"]),
    ("replay of a missing folder", ["replay", "{tmp}/nowhere", "--out", "{tmp}/rp"], ["nowhere", "no such run folder"]),
    ("replay into the recorded run", ["replay", "{earlier}", "--out", "{earlier}"], ["--out", "must differ"]),
    ("replay into an earlier run", ["replay", "{cut}", "--partial", "--out", "{earlier}"], ["--out", "earlier run"]),
    ("replay of a truncated bus.log", ["replay", "{cut}", "--out", "{tmp}/rp"],
     ["bus.log", "incomplete", "last complete step", "--partial"]),
    ("replay of a damaged bus.log", ["replay", "{flipped}", "--out", "{tmp}/rp"], ["bus.log", "checksum"]),
    ("redecide of a truncated bus.log", ["redecide", "{cut}", "--av", "av0"], ["bus.log", "last complete step"]),
    ("redecide unknown AV", ["redecide", "{earlier}", "--av", "av9"], ["--av", "av9"]),
    ("controller seed -1", ["controller", "--run", "r", "--av", "av0", "--seed", "-1"], ["--seed", "-1"]),
    ("controller run id with '/'", ["controller", "--run", "a/b", "--av", "av0"], ["--run", "a/b"]),
    ("controller av id with '*'", ["controller", "--run", "r", "--av", "a*"], ["--av", "a*"]),
    ("controller wait nan", ["controller", "--run", "r", "--av", "av0", "--wait-s", "nan"], ["--wait-s", "nan"]),
    ("controller sumo is no process", ["controller", "--run", "r", "--av", "av0", "--controller", "sumo"],
     ["--controller", "sumo"]),
    ("predictor seed -1", ["predictor", "collect", "--out", "{tmp}/d.npz", "--seed", "-1"], ["--seed", "-1"]),
    ("predictor episodes zero", ["predictor", "collect", "--out", "{tmp}/d.npz", "--seed", "1", "--episodes", "0"],
     ["--episodes", "positive integer"]),
    ("predictor sigma nan", ["predictor", "collect", "--out", "{tmp}/d.npz", "--seed", "1", "--sigma-max", "nan"],
     ["--sigma-max", "nan"]),
    ("predictor out exists", ["predictor", "collect", "--out", "{tmp}/afile", "--seed", "1"],
     ["--out", "exists", "--force"]),
    ("predictor data missing", ["predictor", "train", "--data", "{tmp}/none.npz", "--out", "{tmp}/m.pt"],
     ["--data", "none.npz"]),
    ("predictor data is a folder", ["predictor", "train", "--data", "{tmp}", "--out", "{tmp}/m.pt"],
     ["--data", "a folder"]),
]


def digest(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """An earlier run, copies of it with a cut and a damaged bus.log, and a few paths to aim bad flags at."""
    tmp = tmp_path_factory.mktemp("bad")
    earlier = tmp / "earlier"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", "parking-6x4", "--controller", "reference", "--steps",
                        "20", "--seed", "1", "--deadline-ms", "20000", "--out", str(earlier)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    log = (earlier / "bus.log").read_bytes()
    for name, data in (("cut", log[: len(log) // 2]), ("flipped", log[:2000] + bytes([log[2000] ^ 1]) + log[2001:])):
        (tmp / name).mkdir()
        (tmp / name / "config.json").write_bytes((earlier / "config.json").read_bytes())
        (tmp / name / "bus.log").write_bytes(data)
    (tmp / "afile").write_text("x")
    (tmp / "notes").mkdir()
    (tmp / "notes" / "todo.txt").write_text("mine")
    return tmp, earlier, digest(earlier)


def expand(argv, tmp, earlier):
    return [a.format(tmp=tmp, earlier=earlier, cut=tmp / "cut", flipped=tmp / "flipped") for a in argv]


def check(code, err, words, tmp, earlier, before):
    line = err.strip()
    assert code == 2, err
    assert "Traceback" not in err and len(line.splitlines()) == 1, err
    assert line.startswith("cosim: error: "), err
    for w in words:
        assert w in line, (w, line)
    assert digest(earlier) == before  # the earlier run is untouched
    assert not (tmp / "rp").exists() and (tmp / "notes" / "todo.txt").read_text() == "mine"


@pytest.mark.parametrize("case, text, words", SCENARIOS, ids=[c[0] for c in SCENARIOS])
def test_bad_scenario_file(world, case, text, words, capsys):
    tmp, earlier, before = world
    f = tmp / f"{case.replace(' ', '_')}.toml"
    f.write_text(text)
    out = tmp / "never"
    code = cli.main(["run", str(f), "--controller", "sumo", "--steps", "3", "--out", str(out)])
    check(code, capsys.readouterr().err, [str(f), *words], tmp, earlier, before)
    assert not out.exists()  # checked before anything is written


@pytest.mark.parametrize("case, argv, words", FLAGS, ids=[c[0] for c in FLAGS])
def test_bad_flag_or_run_folder(world, case, argv, words, capsys):
    tmp, earlier, before = world
    argv = expand(argv, tmp, earlier)
    if argv[0] == "run" and "--out" not in argv:
        argv += ["--out", str(tmp / "never")]
    code = cli.main(argv)
    check(code, capsys.readouterr().err, expand(words, tmp, earlier), tmp, earlier, before)
    assert not (tmp / "never").exists()


SUBPROCESS = ["seed huge", "run id with key characters", "out is an earlier run", "replay of a truncated bus.log",
              "redecide of a truncated bus.log", "controller seed -1", "predictor data missing"]


@pytest.mark.slow
@pytest.mark.parametrize("case", SUBPROCESS)
def test_the_command_itself(world, case):
    """The same as above through a real ``cosim`` process: its stderr and exit code."""
    tmp, earlier, before = world
    _, argv, words = next(c for c in FLAGS if c[0] == case)
    argv = expand(argv, tmp, earlier)
    if argv[0] == "run" and "--out" not in argv:
        argv += ["--out", str(tmp / "never")]
    r = subprocess.run([sys.executable, "-m", "cosim", *argv], capture_output=True, text=True, timeout=120)
    check(r.returncode, r.stderr, expand(words, tmp, earlier), tmp, earlier, before)


def test_partial_replay_is_the_recorded_prefix_and_says_so(world, capsys):
    tmp, earlier, _ = world
    out = tmp / "partial"
    assert cli.main(["replay", str(tmp / "cut"), "--out", str(out), "--partial"]) == 0
    import json

    s = json.loads((out / "summary.json").read_text())
    assert s["replay"]["partial"] is True and s["status"] == "finished"
    last = s["replay"]["last_complete_step"]
    assert s["steps"] == last + 1 and 0 < last < 19
    full = (earlier / "trajectories.csv").read_text().splitlines()
    mine = (out / "trajectories.csv").read_text().splitlines()
    assert mine == full[: len(mine)] and len(mine) < len(full)
    assert "partial replay" in capsys.readouterr().out


def test_force_replaces_an_earlier_run(world, capsys):
    tmp, earlier, _ = world
    again = tmp / "again"
    argv = ["run", "parking-6x4", "--controller", "sumo", "--steps", "3", "--seed", "2", "--out", str(again)]
    assert cli.main(argv) == 0
    (again / "controller-av9.log").write_text("stale")
    assert cli.main(argv) == 2
    assert cli.main([*argv, "--force"]) == 0
    assert not (again / "controller-av9.log").exists()
    from cosim.recorder import verify_run

    assert verify_run(again) == []
    capsys.readouterr()


def test_a_closed_stdout_pipe_ends_quietly():
    """``cosim scenarios | head -0``: the reader has gone before the output; no traceback, no internal error."""
    p = subprocess.Popen([sys.executable, "-m", "cosim", "scenarios"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    p.stdout.close()  # before the child has started to write
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141
    assert err == ""
