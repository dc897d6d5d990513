import argparse
import json

import pytest

from controllers.predictor.cli import add_predictor_commands, main


@pytest.mark.slow
def test_collect_train_evaluate(tmp_path, capsys):
    train_npz, held, model, out = tmp_path / "t.npz", tmp_path / "h.npz", tmp_path / "m.pt", tmp_path / "ev"
    assert main(["collect", "--out", str(train_npz), "--seed", "1", "--episodes", "30"]) == 0
    assert main(["collect", "--out", str(held), "--seed", "2", "--episodes", "10"]) == 0
    assert main(["train", "--data", str(train_npz), "--out", str(model), "--epochs", "1", "--hidden", "16"]) == 0
    assert model.exists() and model.with_suffix(".loss.png").stat().st_size > 1000
    assert main(["evaluate", "--model", str(model), "--data", str(held), "--out", str(out), "--samples", "16"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for k in ("mse", "per_dim_mse", "coverage_1sigma", "coverage_2sigma", "coverage_3sigma", "baseline_mse", "n",
              "definition"):
        assert k in m
    assert set(m["baseline_mse"]) == {"persistence", "zero_action"}
    assert set(m["coverage_2sigma"]) == {"x", "y", "vx", "vy", "h", "overall"}
    assert 0 <= m["coverage_1sigma"]["overall"] <= m["coverage_2sigma"]["overall"] <= 1

    # Bad input: exit code 2, the file named, no traceback.
    capsys.readouterr()
    assert main(["evaluate", "--model", str(model), "--data", str(train_npz), "--out", str(out)]) == 2
    assert "training dataset" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "none.npz"), "--out", str(model)]) == 2
    err = capsys.readouterr().err
    assert "none.npz" in err and "not found" in err and "Traceback" not in err
    (tmp_path / "junk.pt").write_text("junk")
    assert main(["evaluate", "--model", str(tmp_path / "junk.pt"), "--data", str(held), "--out", str(out)]) == 2
    assert "junk.pt" in capsys.readouterr().err


def test_commands_attach_to_a_parent_parser():
    parser = argparse.ArgumentParser(prog="cosim")
    sub = parser.add_subparsers(dest="cmd")
    pred = sub.add_parser("predictor").add_subparsers(dest="sub", required=True)
    add_predictor_commands(pred)
    args = parser.parse_args(["predictor", "collect", "--out", "x.npz", "--seed", "3"])
    assert callable(args.func) and args.seed == 3
