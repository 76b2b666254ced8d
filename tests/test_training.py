"""ccmbrl.training.fit: checks, determinism, divergence, checkpoints, logging, quality."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.logger import configure

from ccmbrl.data import TransitionDataset, collect
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import AE, E2C, MODELS, WorldModel
from ccmbrl.models.nets import ConvWorldModel
from ccmbrl.training import NonFiniteLossError, evaluate, fit

# The E2C-family (conv encoder / decoder) models; MLP and FrameAE: tests/test_control_models.py
CONV_MODELS = sorted(n for n, c in MODELS.items() if issubclass(c, ConvWorldModel))

SMALL = (2, 16, 16)
BOX = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)


def _tiny(n=24, shape=SMALL, action_space=BOX, seed=0, float_obs=False):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g)
    nxt = torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g)
    if float_obs:
        obs, nxt = obs.float() / 255, nxt.float() / 255
    if isinstance(action_space, gym.spaces.Discrete):
        action = torch.randint(0, action_space.n, (n,), generator=g)
    else:
        action = (torch.rand(n, 1, generator=g) * 4 - 2).float()
    return TransitionDataset.from_tensors(
        obs=obs,
        action=action,
        next_obs=nxt,
        observation_space=gym.spaces.Box(0, 255, shape, np.uint8),
        action_space=action_space,
    )


def _params(model):
    return torch.cat([p.detach().flatten().clone() for p in model.parameters()])


@pytest.mark.parametrize("name", CONV_MODELS)
def test_fit_history_and_determinism(name):
    ds = _tiny()
    runs = []
    for _ in range(2):
        torch.manual_seed(1)
        model = MODELS[name](SMALL, 1)
        hist = fit(
            model, ds, plugins=[ControllabilityLoss(beta=0.1)], epochs=2, batch_size=10, seed=3
        )
        runs.append(_params(model))
    assert len(hist) == 2 and hist[-1]["epoch"] == 2.0 and hist[-1]["train/n_updates"] == 6.0
    for key in (
        "train/loss",
        "train/recon_bce",
        "controllability/log_det_W",
        "controllability/beta",
    ):
        assert np.isfinite(hist[-1][key])
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)
    assert not model.training


def test_discrete_actions_are_one_hot():
    ds = _tiny(action_space=gym.spaces.Discrete(3))
    model = E2C(SMALL, 3)
    seen = []
    fit(
        model, ds, plugins=[lambda m, b, z: (z.sum() * 0, seen.append(b["action"]) or {})], epochs=1
    )
    a = torch.cat(seen)
    assert a.shape == (24, 3) and torch.all(a.sum(-1) == 1)


def test_custom_plugin_info_is_logged_and_loss_added():
    ds = _tiny()
    model = AE(SMALL, 1)
    plugin = lambda m, b, z: (z.square().mean(), {"custom/z2": z.square().mean().item()})
    hist = fit(model, ds, plugins=[plugin], epochs=1, batch_size=24, seed=0)
    h = hist[0]
    assert "custom/z2" in h
    assert h["train/loss"] == pytest.approx(h["train/model_loss"] + h["custom/z2"], rel=1e-5)


def test_dataset_mismatch_and_bad_input():
    model = E2C(SMALL, 1)
    with pytest.raises(ValueError, match="obs_shape|expects"):
        fit(model, _tiny(shape=(2, 12, 12)), epochs=1)
    with pytest.raises(ValueError, match="action_dim"):
        fit(model, _tiny(action_space=gym.spaces.Discrete(2)), epochs=1)
    bad = _tiny(float_obs=True)
    bad.obs[3, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        fit(model, bad, epochs=1)
    with pytest.raises(ValueError, match="lr"):
        fit(model, _tiny(), epochs=1, lr=0.0)
    with pytest.raises(TypeError, match="callable"):
        fit(model, _tiny(), epochs=1, plugins=[42])


def test_non_finite_loss_stops_and_keeps_last_good_parameters(tmp_path):
    ds = _tiny()
    model = E2C(SMALL, 1)
    calls = {"n": 0}

    def explode(m, b, z):
        calls["n"] += 1
        bad = calls["n"] >= 3
        return (z.sum() * (float("nan") if bad else 0.0)), {}

    snapshot = {}
    with pytest.raises(NonFiniteLossError, match="epoch 1, update 3"):
        fit(
            model,
            ds,
            plugins=[explode, lambda m, b, z: (snapshot.update(p=_params(m)) or z.sum() * 0, {})],
            epochs=1,
            batch_size=8,
        )
    assert torch.isfinite(_params(model)).all()
    torch.testing.assert_close(_params(model), snapshot["p"])  # the failing step was not applied


def test_checkpoint_and_init_from(tmp_path):
    ds = _tiny()
    torch.manual_seed(0)
    base = E2C(SMALL, 1)
    ckpt = tmp_path / "base.pt"
    seen = []
    fit(base, ds, epochs=2, checkpoint=ckpt, seed=0, callback=lambda e, m, mod: seen.append(e))
    assert seen == [1, 2] and ckpt.is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["base.pt"]  # atomic: no temporary left
    torch.testing.assert_close(_params(WorldModel.load(ckpt)), _params(base))
    tuned = E2C(SMALL, 1)
    fit(tuned, ds, epochs=1, init_from=ckpt, lr=1e-12, seed=0)
    torch.testing.assert_close(_params(tuned), _params(base), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="same config"):
        fit(E2C(SMALL, 1, architecture="auto"), ds, epochs=1, init_from=ckpt)
    stopped = fit(E2C(SMALL, 1), ds, epochs=5, callback=lambda e, m, mod: False)
    assert len(stopped) == 1


def test_tensorboard_runs_and_sb3_logger(tmp_path):
    ds = _tiny()
    for _ in range(2):
        fit(E2C(SMALL, 1), ds, epochs=1, tensorboard_log=str(tmp_path / "runs"))
    runs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert runs == ["E2C_1", "E2C_2"]
    assert any(
        f.name.startswith("events.out.tfevents") for f in (tmp_path / "runs/E2C_1").iterdir()
    )
    logger = configure(str(tmp_path / "agent"), ["csv"])
    fit(E2C(SMALL, 1), ds, epochs=2, plugins=[ControllabilityLoss(beta=0.2)], logger=logger)
    # a passed-in logger is recorded into, not dumped: its owner dumps at its own step
    keys = set(logger.name_to_value)
    assert {"train/recon_bce", "train/loss", "controllability/log_det_W"} <= keys
    logger.dump(step=1)
    header = (tmp_path / "agent" / "progress.csv").read_text().splitlines()[0]
    assert "controllability/beta" in header and "train/kl" in header


# -- quality on real pendulum data (one module-scoped dataset, models trained once) ---------------
@pytest.fixture(scope="module")
def pendulum():
    ds = collect("ccmbrl/PixelPendulum-v1", 600, sampler="uniform", seed=0)
    return ds[:400], ds[400:]


@pytest.fixture(scope="module")
def trained(pendulum):
    """β = 0 trained past E2C's mean-image plateau (~350 updates); β = 1, 5 for 1 epoch, same seed.

    The β = 0 run's held-out ln det W after its first epoch is the same-seed comparison point.
    """
    train, test = pendulum
    probe = [ControllabilityLoss(beta=0.0)]
    kw = dict(batch_size=16, lr=2e-3, max_grad_norm=20.0, seed=0)
    out = {}

    def after_first(epoch, metrics, model):
        if epoch == 1:
            out["log_det_0"] = evaluate(model, test, plugins=probe)["controllability/log_det_W"]

    torch.manual_seed(0)
    out[0.0] = E2C.for_env("ccmbrl/PixelPendulum-v1")
    out["hist_0"] = fit(out[0.0], train, epochs=14, callback=after_first, **kw)
    for beta in (1.0, 5.0):
        torch.manual_seed(0)
        model = E2C.for_env("ccmbrl/PixelPendulum-v1")
        out[f"hist_{beta}"] = fit(
            model, train, plugins=[ControllabilityLoss(beta=beta)], epochs=1, **kw
        )
        out[beta] = model
    return out


def test_beta_raises_held_out_log_det(pendulum, trained):
    _, test = pendulum
    probe = [ControllabilityLoss(beta=0.0)]
    ld = {
        b: evaluate(trained[b], test, plugins=probe)["controllability/log_det_W"]
        for b in (1.0, 5.0)
    }
    assert ld[1.0] > trained["log_det_0"] + 1.0
    assert all(np.isfinite(v) for v in ld.values())


def test_beta_5_stays_finite(trained):
    assert all(np.isfinite(v) for h in trained["hist_5.0"] for v in h.values())
    assert torch.isfinite(_params(trained[5.0])).all()


def test_reconstruction_beats_mean_image(pendulum, trained):
    train, test = pendulum
    x = test.obs.float() / 255
    mean = (train.obs.float() / 255).mean(0, keepdim=True).clamp(1e-4, 1 - 1e-4).expand_as(x)
    baseline = torch.nn.functional.binary_cross_entropy(mean, x, reduction="sum").item() / len(x)
    recon = evaluate(trained[0.0], test)["train/recon_bce"]
    assert recon < 0.8 * baseline, (recon, baseline)


# -- the recipe: declared stages run in order by train_model (issue 19) -------------------------
def _record_stages(monkeypatch):
    """Replace ``fit`` and the recipe's ``fit_dynamics`` runner by recorders of each stage's
    arguments."""
    from ccmbrl import recipes, training

    calls = []

    def fake_fit(model, dataset, **kw):
        calls.append(("fit", type(model).__name__, kw))
        return [{"train/loss": 0.0}] * kw["epochs"]

    def fake_fit_dynamics(model, dataset, **kw):
        calls.append(("fit_dynamics", type(model).__name__, kw))
        return [{"train/loss": 0.0}] * kw["epochs"]

    monkeypatch.setattr(training, "fit", fake_fit)
    monkeypatch.setitem(recipes.STAGE_RUNNERS, "fit_dynamics", fake_fit_dynamics)
    return calls


def _settings(kw):
    return {k: kw[k] for k in ("epochs", "batch_size", "lr")}


def test_train_model_runs_frame_ae_stages_with_the_same_settings(monkeypatch):
    from ccmbrl.models import FrameAE
    from ccmbrl.recipes import train_model

    calls = _record_stages(monkeypatch)
    model = FrameAE.for_env("ccmbrl/PixelPendulum-v1")
    assert [s.name for s in model.recipe_stages()] == ["model", "dynamics"]
    plugins = [ControllabilityLoss(beta=0.5)]
    history = train_model(model, None, plugins=plugins, seed=7, tensorboard_log="runs")
    (first, *_, fit_kw), (second, *_, dyn_kw) = calls
    assert (first, second) == ("fit", "fit_dynamics")  # autoencoder, then latent dynamics
    assert _settings(fit_kw) == {"epochs": 15, "batch_size": 128, "lr": 1e-3}
    assert fit_kw["plugins"] == () and fit_kw["tensorboard_log"] == "runs" and fit_kw["seed"] == 7
    assert _settings(dyn_kw) == {"epochs": 60, "batch_size": 256, "lr": 1e-3}
    assert dyn_kw["plugins"] == plugins and "tensorboard_log" not in dyn_kw and dyn_kw["seed"] == 7
    assert len(history) == 75 and all(set(h) == {"dynamics/train/loss"} for h in history[15:])

    calls.clear()  # the agent's refits, and the caller's overrides
    train_model(model, None, refit=True)
    assert [_settings(kw)["epochs"] for *_, kw in calls] == [15, 100]
    calls.clear()
    train_model(model, None, epochs=2, batch_size=64, lr=5e-4, dynamics_epochs=4)
    assert [_settings(kw) for *_, kw in calls] == [
        {"epochs": 2, "batch_size": 64, "lr": 5e-4},
        {"epochs": 4, "batch_size": 256, "lr": 1e-3},
    ]


def test_the_dynamics_stage_is_the_recipes_runner_not_a_model_method(monkeypatch):
    from ccmbrl.models import FrameAE
    from ccmbrl.recipes import train_model

    calls = _record_stages(monkeypatch)
    assert not hasattr(FrameAE, "fit_dynamics")  # one home: ccmbrl.recipes.fit_dynamics

    class OwnRefit(FrameAE):  # the old hook, written by a subclass: refused, not shadowed
        def fit_dynamics(self, dataset, **kw):
            return []

    with pytest.raises(TypeError, match="defines fit_dynamics"):
        train_model(OwnRefit.for_env("ccmbrl/PixelPendulum-v1"), None)
    assert [kind for kind, *_ in calls] == ["fit"]  # the autoencoder ran, the refit did not


@pytest.mark.parametrize(
    "name, settings",
    [
        ("E2C", {"epochs": 15, "batch_size": 128, "lr": 1e-3}),  # its frame code's recipe
        ("AE", {"epochs": 20, "batch_size": 256, "lr": 3e-4}),  # the generic recipe
        ("MLP", {"epochs": 100, "batch_size": 256, "lr": 1e-3}),
    ],
)
def test_train_model_runs_one_stage_models_with_the_same_settings(monkeypatch, name, settings):
    from ccmbrl.recipes import GENERIC, train_model

    assert GENERIC == {"epochs": 20, "batch_size": 256, "lr": 3e-4}
    calls = _record_stages(monkeypatch)
    shape = (3,) if name == "MLP" else SMALL
    model = MODELS[name](shape, 1)
    assert [s.name for s in model.recipe_stages()] == ["model"]
    plugins = [ControllabilityLoss(beta=0.5)]
    train_model(model, None, plugins=plugins, seed=1, logger="L", dynamics_epochs=9)
    ((kind, cls, kw),) = calls  # dynamics_epochs has no stage to go to
    assert (kind, cls) == ("fit", name) and _settings(kw) == settings
    assert kw["plugins"] == plugins and kw["logger"] == "L" and kw["seed"] == 1
    calls.clear()
    train_model(model, None, refit=True)  # no refit_epochs declared: the same epochs
    assert [_settings(kw) for *_, kw in calls] == [settings]
