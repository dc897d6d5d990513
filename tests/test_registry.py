"""Controller specs ``NAME[:key=value,...]``: parsed onto the controller's config dataclass, errors as one line."""

from __future__ import annotations

import subprocess
import sys

import pytest

from controllers.aif import AIFConfig, AIFController
from controllers.mpc import MPCConfig
from controllers.registry import make_controller, parse_spec, spec_problem, spec_slug
from cosim.study import spec as study_spec


def test_a_plain_name_has_no_config():
    assert parse_spec("aif") == ("aif", None)
    assert parse_spec("sumo", ("sumo",)) == ("sumo", None)


def test_options_set_typed_fields_top_level_nested_and_by_unique_leaf():
    name, cfg = parse_spec("aif:vfe=off")
    assert name == "aif" and cfg.vfe.enabled is False and cfg.vfe.threshold == AIFConfig().vfe.threshold
    _, cfg = parse_spec("aif: refine_predictor=on, vfe.threshold=6 ,horizon_s=2.4,selection=sample,"
                        "local_std=1/0.2,budget_ms=none,score_window=50")
    assert cfg.vfe.refine_predictor is True and cfg.vfe.threshold == 6.0 and isinstance(cfg.vfe.threshold, float)
    assert cfg.horizon_s == 2.4 and cfg.selection == "sample" and cfg.local_std == (1.0, 0.2)
    assert cfg.vfe.budget_ms is None and cfg.vfe.score_window == 50
    assert cfg.vfe.enabled and cfg.n_prior == AIFConfig().n_prior  # everything else: the defaults
    _, cfg = parse_spec("mpc:samples=64,temperature=1.5")
    assert cfg == MPCConfig(samples=64, temperature=1.5)


@pytest.mark.parametrize("spec, expected", [
    ("aif:colour=red", "unknown option 'colour' of AIFConfig; expected one of horizon_s"),
    ("aif:vfe.colour=1", "unknown option 'vfe.colour': vfe has no field 'colour'"),
    ("aif:vfe=maybe", "option 'vfe' = 'maybe': expected on or off"),
    ("aif:n_prior=2.5", "option 'n_prior' = '2.5': expected an integer"),
    ("aif:threshold=nan", "option 'threshold' = 'nan': expected a finite number"),
    ("aif:selection=best", "expected one of argmin, sample, average"),
    ("aif:horizon_s=0", "option 'horizon_s' = '0': rejected by AIFConfig"),
    ("aif:local_std=1", "expected 2 '/'-separated values"),
    ("aif:horizon_s", "option 'horizon_s': expected key=value"),
    ("aif:horizon_s=3,horizon_s=4", "given twice"),
    ("aif:", "expected key=value"),
    ("aif:pref=off", "pref is a group of settings"),
    ("reference:x=1", "'reference' takes no options"),
    ("sumo:x=1", "'sumo' takes no options"),
    ("nope", "unknown controller 'nope'; expected one of aif"),
])
def test_bad_specs_say_what_is_wrong_in_one_line(spec, expected):
    why = spec_problem(spec, ("sumo",))
    assert why is not None and expected in why and "\n" not in why, why


def test_the_controller_gets_the_config():
    ctrl = make_controller("aif:vfe=off,horizon_s=1.6", 3)
    assert isinstance(ctrl, AIFController) and ctrl.cfg.horizon_s == 1.6 and not ctrl.vfe.cfg.enabled


def test_folder_names_are_sanitized():
    assert spec_slug("aif:vfe=off,refine_predictor=on") == "aif_vfe-off_refine_predictor-on"
    cell = study_spec.Cell("parking-6x4", None, (), "aif:vfe=off,lr=0.1")
    assert ":" not in cell.name and "," not in cell.name and "=" not in cell.name


@pytest.mark.parametrize("cmd", [["run", "parking-6x4"], ["controller", "--run", "x", "--av", "av0"]])
def test_cosim_rejects_a_bad_spec_before_starting(tmp_path, cmd):
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "cosim", *cmd, "--controller", "aif:colour=red",
                        *(["--out", str(out)] if cmd[0] == "run" else [])], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "--controller 'aif:colour=red': unknown option 'colour'" in r.stderr
    assert not out.exists()
