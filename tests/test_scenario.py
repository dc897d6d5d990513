import subprocess
import sys

import pytest

import networks
from cosim import scenario
from cosim.core.errors import UserError

GOOD = """
network = "parking-6x4"
seed = 3
[[av]]
id = "av0"
goal = "B1"
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_builtins_load():
    names = scenario.builtin_scenarios()
    assert {"parking-6x4", "parking-10x6", "unmarked-road"} <= set(names)
    for n in names:
        s = scenario.load(n, networks.names())
        assert s.avs and s.step_length > 0 and s.description


def test_paper_scenarios_have_the_papers_counts():
    s = scenario.load("parking-6x4")
    assert (len(s.avs), len(s.parked)) == (2, 2)
    assert len(networks.get(s.network).lot.spots) == 6
    s = scenario.load("parking-10x6")
    assert (len(s.avs), len(s.parked)) == (3, 3)
    assert len(networks.get(s.network).lot.spots) == 10


def test_defaults_and_user_path(tmp_path):
    s = scenario.load(write(tmp_path, GOOD), networks.names())
    assert (s.seed, s.step_length, s.steps, s.avs[0].start) == (3, 0.1, 600, None)


@pytest.mark.parametrize("text, field, value", [
    (GOOD.replace('seed = 3', 'seed = "x"'), "seed", "'x'"),
    (GOOD.replace('seed = 3', 'seed = -1'), "seed", "-1"),
    (GOOD.replace('network = "parking-6x4"', 'network = "nope"'), "network", "'nope'"),
    ("step_length = 0\n" + GOOD, "step_length", "0"),
    ("steps = 1.5\n" + GOOD, "steps", "1.5"),
    ('colour = "red"\n' + GOOD, "colour", None),
    (GOOD.replace('goal = "B1"', 'goal = 7'), "av[0].goal", "7"),
    (GOOD.replace('id = "av0"', 'id = "a/b"'), "av[0].id", "'a/b'"),
    (GOOD + '[[flow]]\ntype = "tank"\nroute = "east"\nvehs_per_hour = 5\n', "flow[0].type", "'tank'"),
    (GOOD + '[[flow]]\ntype = "car"\nroute = "east"\nvehs_per_hour = -5\n', "flow[0].vehs_per_hour", "-5"),
    ('process_noise = [0, 0, 0]\n' + GOOD, "process_noise", "[0, 0, 0]"),
    (GOOD.replace('goal = "B1"', 'goal = "B1"\nstart = "left"'), "av[0].start", "'left'"),
])
def test_bad_fields_name_file_field_value(tmp_path, text, field, value):
    p = write(tmp_path, text)
    with pytest.raises(UserError) as e:
        scenario.load(p, networks.names())
    msg = str(e.value)
    assert str(p) in msg and field in msg
    if value is not None:
        assert value in msg


def test_missing_field_and_bad_toml(tmp_path):
    with pytest.raises(UserError, match="missing field 'network'"):
        scenario.load(write(tmp_path, GOOD.replace('network = "parking-6x4"', "")))
    with pytest.raises(UserError, match="not valid TOML"):
        scenario.load(write(tmp_path, "network = \n"))
    with pytest.raises(UserError, match="no such scenario"):
        scenario.load(tmp_path / "absent.toml")


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_cli_bad_input_exits_2_without_traceback(tmp_path):
    bad = write(tmp_path, GOOD.replace('goal = "B1"', 'goal = "Z9"'))
    r = run_cli("run", str(bad), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "av[0].goal" in r.stderr and "'Z9'" in r.stderr and str(bad) in r.stderr
    r = run_cli("run", "parking-6x4", "--controller", "nope", "--out", str(tmp_path / "o2"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "nope" in r.stderr


@pytest.mark.slow
def test_cli_lists_scenarios():
    r = run_cli("scenarios")
    assert r.returncode == 0
    assert "parking-6x4" in r.stdout and "unmarked-road" in r.stdout
