import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.predictor import (
    DEFAULT_MODEL,
    ModelConfig,
    MotionPredictor,
    PredictorError,
    SamplerConfig,
    TrainConfig,
    collect,
    load_predictor,
    refine,
    reverse_dataset,
    save_checkpoint,
    train,
)
from controllers.predictor.evaluate import coverage, evaluate, variance_scale
from controllers.predictor.model import censored_gaussian_nll
from controllers.predictor.reverse import Transitions
from cosim.core import dynamics as dyn

P = dyn.VehicleParams()


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-3, 3),
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-3, 3),
)
def test_features_are_goal_relative(tx, ty, rot, gx, gy, gh):
    pred = MotionPredictor(P, 0.1)
    s = torch.tensor([[1.0, 2.0, 1.5, -0.5, -0.32]], dtype=torch.float64)
    s[0, 2:4] = torch.tensor([math.cos(-0.32), math.sin(-0.32)]) * 1.6
    g = torch.tensor([[gx, gy, gh]], dtype=torch.float64)
    c, sn = math.cos(rot), math.sin(rot)
    R = torch.tensor([[c, -sn], [sn, c]], dtype=torch.float64)
    s2 = s.clone()
    s2[0, :2] = R @ s[0, :2] + torch.tensor([tx, ty], dtype=torch.float64)
    s2[0, 2:4] = R @ s[0, 2:4]
    s2[0, 4] = s[0, 4] + rot
    g2 = g.clone()
    g2[0, :2] = R @ g[0, :2] + torch.tensor([tx, ty], dtype=torch.float64)
    g2[0, 2] = g[0, 2] + rot
    torch.testing.assert_close(pred.features(s, g), pred.features(s2, g2), atol=1e-9, rtol=1e-9)


def test_censored_nll_is_the_clipped_gaussian_likelihood():
    mean, std = torch.tensor([0.5]), torch.tensor([2.0])
    lo, hi = torch.tensor([-1.0]), torch.tensor([1.0])
    n = torch.distributions.Normal(mean, std)
    inside = censored_gaussian_nll(torch.tensor([0.2]), mean, std, lo, hi)
    torch.testing.assert_close(inside, -n.log_prob(torch.tensor([0.2])))
    at_hi = censored_gaussian_nll(hi, mean, std, lo, hi)
    torch.testing.assert_close(at_hi, -torch.log(1 - n.cdf(hi)))
    at_lo = censored_gaussian_nll(lo, mean, std, lo, hi)
    torch.testing.assert_close(at_lo, -torch.log(n.cdf(lo)))


def test_coverage_known_answer():
    err = np.array([[0.5, 0.0], [1.5, -2.5], [-0.99, 3.5], [2.0, 0.1]])
    std = np.ones_like(err)
    cov = coverage(np.c_[err, err, err[:, :1]], np.c_[std, std, std[:, :1]])
    assert cov["coverage_1sigma"]["x"] == 0.5 and cov["coverage_1sigma"]["y"] == 0.5
    assert cov["coverage_2sigma"]["x"] == 1.0 and cov["coverage_2sigma"]["y"] == 0.5
    assert cov["coverage_3sigma"]["y"] == 0.75
    assert cov["coverage_1sigma"]["overall"] == pytest.approx(10 / 20)


def test_variance_scale_known_answer():
    # Errors drawn with 2x, 1x and 0.5x the predicted std: σ-scaling finds those factors, and the scaled
    # std then covers the Gaussian shares.
    rng = np.random.default_rng(3)
    std = rng.uniform(0.1, 1.0, (50000, 5))
    true_factor = np.array([2.0, 1.0, 0.5, 1.0, 3.0])
    err = std * true_factor * rng.standard_normal(std.shape)
    c = variance_scale(err, std)
    np.testing.assert_allclose(c, true_factor, rtol=0.02)
    cov = coverage(err, std * c)
    for k, ideal in ((1, 0.6827), (2, 0.9545), (3, 0.9973)):
        assert all(abs(v - ideal) < 0.01 for v in cov[f"coverage_{k}sigma"].values())
    assert variance_scale(np.array([[3.0, -1.0]]), np.array([[1.5, 2.0]])).tolist() == [2.0, 0.5]


def _exact_predictor(action, noise_std):
    """A predictor whose action law is a point mass at ``action`` and whose Σ^{1/2} is ``noise_std``."""
    pred = MotionPredictor(P, 0.1, ModelConfig(sigma_floor=1e-6))
    last = pred.encoder[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias[:2] = torch.tensor(action) / pred.half_range
        last.bias[2:4] = -30.0
        pred.log_noise_std.copy_(torch.log(torch.tensor(noise_std)))
    return pred.eval()


def test_metrics_known_answer():
    # Next states = bicycle model under a known action + Gaussian noise of known std: the exact predictor
    # must find MSE = mean σ², coverage = the Gaussian shares, and the true action as "persistence".
    rng = np.random.default_rng(0)
    n = 40000
    s = dyn.make_state(rng.uniform(0, 20, n), rng.uniform(0, 20, n), rng.uniform(-3, 3, n), rng.uniform(-3, 3, n))
    a = np.array([1.0, 0.2])
    sd = np.array([0.05, 0.1, 0.2, 0.3, 0.02])
    nxt = dyn.step(s, np.broadcast_to(a, (n, 2)), P, 0.1) + sd * rng.standard_normal((n, 5))
    tr = Transitions(s, np.broadcast_to(a, (n, 2)).copy(), nxt, np.broadcast_to(a, (n, 2)).copy(),
                     np.zeros((n, 3)), np.zeros(n, int), np.zeros(n, int))
    m = evaluate(_exact_predictor(a.tolist(), sd.tolist()), tr, n_samples=8)
    assert m["n"] == n
    assert m["mse"] == pytest.approx((sd**2).mean(), rel=0.03)
    for d, v in zip(("x", "y", "vx", "vy", "h"), sd, strict=True):
        assert m["per_dim_mse"][d] == pytest.approx(v**2, rel=0.05)
    for k, ideal in ((1, 0.6827), (2, 0.9545), (3, 0.9973)):
        assert abs(m[f"coverage_{k}sigma"]["overall"] - ideal) < 0.01
    assert m["baseline_mse"]["persistence"] == pytest.approx(m["mse"], rel=0.01)
    # An over-confident copy (Σ^{1/2} a third of the truth) under-covers; its std_scale repairs that.
    over = _exact_predictor(a.tolist(), (sd / 3).tolist())
    assert evaluate(over, tr, n_samples=8)["coverage_1sigma"]["overall"] < 0.35
    over.std_scale.fill_(3.0)
    m3 = evaluate(over, tr, n_samples=8)
    assert abs(m3["coverage_1sigma"]["overall"] - 0.6827) < 0.01 and m3["std_scale"]["vy"] == 3.0
    assert m["baseline_mse"]["zero_action"] > m["mse"]
    assert set(m) >= {"mse", "per_dim_mse", "coverage_1sigma", "coverage_2sigma", "coverage_3sigma",
                      "baseline_mse", "n", "definition"}


@pytest.mark.slow
def test_tiny_training_loss_falls_and_refine_improves(tmp_path):
    ds = collect(SamplerConfig(episodes=60, horizon=60), 11)
    pred, info = train(ds, ModelConfig(hidden=32), TrainConfig(epochs=4, batch_size=256))
    h = info["history"]
    assert h["train"][-1]["loss"] < h["train"][0]["loss"] - 0.15
    assert h["val"][-1]["loss"] < h["val"][0]["loss"]
    # Split by episode: every transition of a validation episode is on the validation side.
    tr_all = reverse_dataset(ds)
    assert info["n_val"] == np.isin(tr_all.episode, info["val_episodes"]).sum() > 0
    assert info["n_train"] + info["n_val"] == len(tr_all)
    # The predictive std is calibrated on the validation split: the scale is stored and used.
    assert info["std_scale"] == pred.std_scale.tolist() and len(info["std_scale"]) == 5
    assert all(0.3 < c < 3.0 for c in info["std_scale"]) and info["std_scale"] != [1.0] * 5
    # API shapes.
    tr = reverse_dataset(collect(SamplerConfig(episodes=8, horizon=40), 99))
    st_ = torch.as_tensor(tr.states[:64], dtype=torch.float32)
    g = torch.as_tensor(tr.goals[:64], dtype=torch.float32)
    mean, std = pred.action_distribution(st_, g)
    assert mean.shape == (64, 2) and std.shape == (64, 2) and (std > 0).all()
    assert not mean.requires_grad
    assert pred.state_noise_std.shape == (5,)
    assert pred.features(st_, g).shape == (64, 9)
    # Online refinement on a handful of transitions lowers their loss.
    before, after = refine(pred, tr.states[:64], tr.actions[:64], tr.next_states[:64], tr.goals[:64], steps=30, lr=3e-3)
    assert after < before
    # Checkpoint round trip.
    save_checkpoint(pred, tmp_path / "m.pt", info)
    back = load_predictor(tmp_path / "m.pt")
    torch.testing.assert_close(back.action_distribution(st_, g), pred.action_distribution(st_, g))
    assert back.dt == 0.1 and back.params == P
    torch.testing.assert_close(back.std_scale, pred.std_scale)
    gen = torch.Generator().manual_seed(0)
    _, raw_std, _ = pred.predictive(st_, g, 16, torch.Generator().manual_seed(0))
    pred.std_scale.fill_(1.0)
    _, one_std, _ = pred.predictive(st_, g, 16, gen)
    torch.testing.assert_close(raw_std, one_std * back.std_scale)


def test_load_predictor_errors(tmp_path):
    with pytest.raises(PredictorError, match="nope.pt.*not found"):
        load_predictor(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(PredictorError, match="corrupt"):
        load_predictor(bad)
    other = tmp_path / "other.pt"
    torch.save({"hello": 1}, other)
    with pytest.raises(PredictorError, match="format"):
        load_predictor(other)
    pred = MotionPredictor(P, 0.1)
    save_checkpoint(pred, tmp_path / "ok.pt")
    blob = torch.load(tmp_path / "ok.pt", weights_only=True)
    blob["features"] = "something-else/9"
    torch.save(blob, tmp_path / "feat.pt")
    with pytest.raises(PredictorError, match="features"):
        load_predictor(tmp_path / "feat.pt")
    blob = torch.load(tmp_path / "ok.pt", weights_only=True)
    blob["model_config"]["hidden"] = 7
    torch.save(blob, tmp_path / "arch.pt")
    with pytest.raises(PredictorError, match="config does not match"):
        load_predictor(tmp_path / "arch.pt")
    blob["model_config"]["hidden"] = pred.config.hidden
    blob["model_config"]["activation"] = "tanh"
    torch.save(blob, tmp_path / "act.pt")
    with pytest.raises(PredictorError, match="config does not match.*activation 'tanh'"):
        load_predictor(tmp_path / "act.pt")


def test_checkpoint_carries_the_architecture(tmp_path):
    # A 128-wide SiLU checkpoint from before ModelConfig.activation existed loads as what it is.
    old = MotionPredictor(P, 0.1, ModelConfig(hidden=128, activation="silu")).eval()
    save_checkpoint(old, tmp_path / "old.pt")
    blob = torch.load(tmp_path / "old.pt", weights_only=True)
    del blob["model_config"]["activation"]
    del blob["state_dict"]["std_scale"]  # and from before the calibration: loads uncalibrated
    torch.save(blob, tmp_path / "old.pt")
    back = load_predictor(tmp_path / "old.pt")
    assert back.config.hidden == 128 and isinstance(back.encoder[1], torch.nn.SiLU)
    assert back.std_scale.tolist() == [1.0] * 5
    s = torch.as_tensor(dyn.make_state(np.arange(4.0), np.zeros(4), np.ones(4), np.zeros(4)), dtype=torch.float32)
    g = torch.tensor([[5.0, 0.0, 0.0]]).expand(4, 3)
    torch.testing.assert_close(back.action_distribution(s, g), old.action_distribution(s, g))
    assert isinstance(MotionPredictor(P, 0.1).encoder[1], torch.nn.ReLU)  # the default


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not built")
def test_default_model_loads_and_is_small():
    assert DEFAULT_MODEL.stat().st_size <= 2_000_000
    pred = load_predictor()
    assert pred.dt == 0.1 and pred.params == P
    s = torch.as_tensor(dyn.make_state(np.zeros(3), np.zeros(3), np.ones(3), np.zeros(3)), dtype=torch.float32)
    mean, std = pred.action_distribution(s, torch.tensor([[5.0, 0.0, 0.0]]).expand(3, 3))
    assert torch.isfinite(mean).all() and (std > 0).all()
