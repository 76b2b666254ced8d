"""Issue 21, "safe by default, resumable by default": a diagnostic never stops training, a numeric
failure is a sentence, resume refuses other inputs, one β check, bounded planners, PSD cost
weights, CLI messages that name the CLI fix, and no silent overwrite or relabelling."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import tiny_dataset

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl import cli
from ccmbrl.control import log_det_gramian
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.envs import register_pixel_env
from ccmbrl.losses import ControllabilityLoss, check_beta
from ccmbrl.models import E2C, WorldModel, default_model_name
from ccmbrl.planning import CEM, ICEM, ILQR, MPPI, QuadraticCost, RandomShooting
from ccmbrl.planning.base import MEMORY_FRACTION, physical_memory
from ccmbrl.planning.objectives import check_cost_weight
from ccmbrl.training import NonFiniteLossError, check_dataset_env, evaluate, fit

SHAPE = (2, 16, 16)
BOX = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
PENDULUM = "ccmbrl/PixelPendulum-v1"


def _tiny(n: int = 16, seed: int = 0, action_space: gym.Space = BOX, **kw) -> TransitionDataset:
    return tiny_dataset(n, action_space=action_space, seed=seed, **kw)


def _model() -> E2C:
    torch.manual_seed(0)
    return E2C(SHAPE, 1)


class _Counting(ControllabilityLoss):
    """Counts the linearisations the diagnostic asks for; optionally makes them NaN."""

    def __init__(self, *args, nan: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.linearized, self.nan = 0, nan

    def linearize(self, model, z, a):
        self.linearized += 1
        A, B = super().linearize(model, z, a)
        return (A * math.nan, B) if self.nan else (A, B)


# -- 1. a diagnostic never takes training down -----------------------------------------------------
def test_a_failing_beta_zero_diagnostic_logs_nan_and_training_goes_on():
    model = _model()
    plugin = _Counting(beta=0.0, nan=True, log_every=1)
    history = fit(model, _tiny(), plugins=[plugin], epochs=2, batch_size=8)
    assert len(history) == 2 and plugin.linearized == 4  # every batch measured, none raised
    assert math.isnan(history[-1]["controllability/log_det_W"])
    assert math.isnan(history[-1]["controllability/log_min_eig_W"])
    assert math.isfinite(history[-1]["train/loss"])


def test_a_failing_term_at_beta_above_zero_names_beta_and_the_fix():
    with pytest.raises(NonFiniteLossError, match=r"beta=0\.5.*lower beta or lr"):
        fit(_model(), _tiny(), plugins=[_Counting(beta=0.5, nan=True)], epochs=1, batch_size=8)


def test_the_beta_zero_diagnostic_is_measured_every_kth_training_batch():
    assert ControllabilityLoss(beta=0.0).log_every == 10  # the default
    plugin = _Counting(beta=0.0, log_every=4)
    history = fit(_model(), _tiny(n=20), plugins=[plugin], epochs=1, batch_size=2)  # 10 batches
    assert plugin.linearized == 3  # batches 1, 5 and 9
    assert math.isfinite(history[-1]["controllability/log_det_W"])  # the last measured figure
    assert {"controllability/beta", "controllability/log_min_eig_W"} <= set(history[-1])
    # evaluation (eval mode) measures every batch: held-out figures are never stale
    plugin.linearized = 0
    evaluate(_model(), _tiny(n=20), plugins=[plugin], batch_size=5)
    assert plugin.linearized == 4
    with pytest.raises(ValueError, match="log_every=0 must be >= 1"):
        ControllabilityLoss(beta=0.0, log_every=0)


def test_log_det_falls_back_to_the_svd_where_cholesky_fails():
    """m > 1: a Gramian too large for ``W + eps·I`` to be positive-definite in float32."""
    A = torch.zeros(2, 2)
    B = 1e4 * torch.tensor([[1.541], [-0.2934]]) @ torch.tensor([[-2.179, 0.5684]])  # rank 1
    assert torch.linalg.cholesky_ex(B @ B.T + 1e-6 * torch.eye(2))[1] != 0  # eps lost in rounding
    value = log_det_gramian(A, B, eps=1e-6)
    expect = torch.log(torch.linalg.svdvals(torch.cat([B, A @ B], -1)).square() + 1e-6).sum()
    assert torch.isfinite(value) and torch.allclose(value, expect)
    # a well-conditioned pair still takes the Cholesky path, with the same value as the SVD form
    A, B = torch.eye(2) * 0.5, torch.eye(2)
    C = torch.cat([B, A @ B], -1)
    ref = torch.log(torch.linalg.svdvals(C).square() + 1e-6).sum()
    assert torch.allclose(log_det_gramian(A, B, eps=1e-6), ref, atol=1e-5)


# -- 2. a numeric failure inside the step is a sentence naming lr ---------------------------------
def test_huge_lr_gives_non_finite_loss_error_naming_lr():
    model = _model()
    plugin = ControllabilityLoss(beta=0.0, log_every=1)
    with pytest.raises(NonFiniteLossError, match=r"lr=1000000000\.0"):
        fit(model, _tiny(), plugins=[plugin], epochs=3, batch_size=4, lr=1e9)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_a_linalg_error_in_the_step_becomes_non_finite_loss_error():
    def svd_of_nan(model, batch, z):
        return torch.linalg.svdvals(z[:, :, None] * math.nan).sum(), {}

    with pytest.raises(NonFiniteLossError, match=r"LinAlgError.*lower lr=0\.001"):
        fit(_model(), _tiny(), plugins=[svd_of_nan], epochs=1, batch_size=8, lr=1e-3)

    def shape_bug(model, batch, z):
        return z @ torch.ones(7, 7), {}

    with pytest.raises(RuntimeError, match="cannot be multiplied"):  # other bugs stay themselves
        fit(_model(), _tiny(), plugins=[shape_bug], epochs=1, batch_size=8)


# -- 3. resume refuses other inputs ----------------------------------------------------------------
def test_resume_refuses_another_dataset_of_the_same_size(tmp_path):
    ck = tmp_path / "ck.pt"
    fit(_model(), _tiny(seed=0), epochs=1, batch_size=8, checkpoint=ck)
    with pytest.raises(ValueError, match="with another dataset .*dataset fingerprint: saved"):
        fit(_model(), _tiny(seed=1), epochs=2, batch_size=8, resume=ck)
    fit(_model(), _tiny(seed=0), epochs=2, batch_size=8, resume=ck)  # the same data: accepted


def test_resume_refuses_a_plugin_set_differently(tmp_path):
    ck = tmp_path / "ck.pt"
    fit(_model(), _tiny(), plugins=[ControllabilityLoss(beta=0.5)], epochs=1, checkpoint=ck)
    with pytest.raises(ValueError, match=r"ControllabilityLoss.*beta: saved 0\.5, now 5\.0"):
        fit(_model(), _tiny(), plugins=[ControllabilityLoss(beta=5)], epochs=2, resume=ck)
    with pytest.raises(ValueError, match="criterion: saved 'log_det', now 'log_min_eig'"):
        plugin = ControllabilityLoss(beta=0.5, criterion="log_min_eig")
        fit(_model(), _tiny(), plugins=[plugin], epochs=2, resume=ck)

    def other(model, batch, z):
        return z.new_zeros(()), {}

    with pytest.raises(ValueError, match="plugin 0 of type ccmbrl.losses.ControllabilityLoss"):
        fit(_model(), _tiny(), plugins=[other], epochs=2, resume=ck)
    same = ControllabilityLoss(beta=0.5)
    fit(_model(), _tiny(), plugins=[same], epochs=2, resume=ck)
    assert same.beta == 0.5


# -- 4. one β check --------------------------------------------------------------------------------
def test_check_beta_accepts_any_real_and_refuses_the_rest():
    assert check_beta(np.float32(0.5)) == 0.5 and isinstance(check_beta(np.float32(0.5)), float)
    assert check_beta(1) == 1.0 and check_beta(np.int64(2)) == 2.0
    assert check_beta("auto", allow_auto=True) == "auto"
    assert ControllabilityLoss(beta=np.float32(0.5)).beta == 0.5
    with pytest.raises(TypeError, match="beta=True"):
        check_beta(True)
    with pytest.raises(ValueError, match="beta=nan must be a finite number >= 0"):
        check_beta(math.nan)
    with pytest.raises(ValueError, match="beta=-1 must be"):
        check_beta(-1)
    with pytest.raises(ValueError, match="beta='auto' is not a number: pass a float >= 0$"):
        check_beta("auto")


def test_cli_beta_goes_through_the_same_check(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--env", PENDULUM, "--beta", "nan", "--out", str(tmp_path / "m.pt")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--beta nan: beta=nan must be a finite number >= 0" in err


# -- 5. bounded planning sizes ---------------------------------------------------------------------
def test_planners_refuse_sizes_beyond_the_memory_bound():
    limit = physical_memory()
    assert limit is not None and MEMORY_FRACTION == 0.5
    with pytest.raises(
        ValueError, match="num_samples=1000000000.0 must be an integer >= 1 .write 1000000000,"
    ):
        RandomShooting(num_samples=1e9)
    for make in (
        lambda: RandomShooting(num_samples=10**9),
        lambda: CEM(num_samples=10**9),
        lambda: MPPI(num_samples=10**9),
        lambda: ICEM(horizon=100_000),  # coloured noise: a horizon² basis
        lambda: ILQR(horizon=10**9),
    ):
        with pytest.raises(ValueError, match=r"would need about .* GB per plan call .*horizon="):
            make()
    # the real problem size is checked in plan, before anything is allocated
    planner = RandomShooting(num_samples=10_000, horizon=2_000)  # fine for one latent dimension
    need = planner.plan_bytes(1, 64, 1)[0]
    n = 64 if need > limit * MEMORY_FRACTION else 4096

    class Linear:  # a LatentDynamics that would fail if it were ever rolled out
        action_dim, latent_dim = 1, n

        def transition(self, z, a):
            raise AssertionError("the size check comes before any rollout")

        linearize = transition

    model = Linear()
    with pytest.raises(ValueError, match=rf"latent {n} .*lower horizon .*or num_samples"):
        planner.plan(model, torch.zeros(1, n), QuadraticCost(torch.zeros(n)), BOX)


def test_cli_evaluate_with_a_huge_horizon_is_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["evaluate", "--env", PENDULUM, "--model", "oracle", "--horizon", "10000000",
                  "--starts", "1", "--steps", "1", "-q"])  # fmt: skip
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "horizon=10000000" in err and "Traceback" not in err


# -- 6. cost weights -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "value, match",
    [
        (-1.0, "cost_R=-1.0 must be non-negative"),
        ([1.0, math.nan], "must be a finite"),
        ([[1.0, 0.0], [0.0, -1.0]], r"not positive semi-definite \(smallest eigenvalue .* -1"),
        ([[1.0, 2.0], [2.0, 1.0]], "not positive semi-definite"),
    ],
)
def test_cost_weights_must_be_finite_and_psd(value, match):
    with pytest.raises(ValueError, match=match):
        check_cost_weight(value, "cost_R")
    with pytest.raises(ValueError, match=match.replace("cost_R", "R")):
        QuadraticCost(torch.zeros(2), R=value)


def test_psd_weights_are_kept():
    psd = [[2.0, 1.0], [1.0, 2.0]]
    assert torch.equal(check_cost_weight(psd, "Q"), torch.tensor(psd))
    assert check_cost_weight(0.0, "R").item() == 0.0


def test_evaluator_refuses_a_negative_state_r(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["evaluate", "--env", PENDULUM, "--model", "oracle", "--state-r", "-1",
                  "--starts", "1", "--steps", "1", "-q"])  # fmt: skip
    assert exc.value.code == 2 and "state_R=-1.0 must be non-negative" in capsys.readouterr().err


# -- 7. the CLI names the CLI fix ------------------------------------------------------------------
def test_cli_train_on_data_of_another_time_step_names_the_flag(capsys, tmp_path):
    data = collect(PENDULUM, 8, env_kwargs={"dt": 0.05}, seed=0)
    data.save(tmp_path / "d05")
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--env", PENDULUM, "--data", str(tmp_path / "d05"), "--model", "E2C",
                  "--epochs", "1", "--out", str(tmp_path / "m.pt"), "-q"])  # fmt: skip
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--env-kwarg dt=0.05" in err and "0.1" in err
    assert "trained_on" not in err


def test_cli_evaluate_refuses_a_model_of_another_time_step(capsys, tmp_path):
    env = gym.make(PENDULUM, dt=0.05)
    E2C.for_env(env).save(tmp_path / "m05.pt")
    env.close()
    with pytest.raises(SystemExit) as exc:
        cli.main(["evaluate", "--env", PENDULUM, "--model", str(tmp_path / "m05.pt"),
                  "--starts", "1", "--steps", "1", "-q"])  # fmt: skip
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "time step 0.05" in err and "time step 0.1" in err
    assert "--env-kwarg dt=0.05" in err


# -- 8. no silent overwrite, no relabelling --------------------------------------------------------
def test_register_pixel_env_refuses_builtin_and_taken_ids():
    with pytest.raises(ValueError, match="ccmbrl/ namespace.*'my/PixelPendulum-v1'"):
        register_pixel_env(PENDULUM, "Pendulum-v1", size=(32, 32), renderer="Pendulum-v1")
    assert gym.spec(PENDULUM).kwargs["size"] == (48, 48)  # untouched
    register_pixel_env("test/Overwrite-v0", "Pendulum-v1", size=(32, 32), renderer="Pendulum-v1")
    register_pixel_env("test/Overwrite-v0", "Pendulum-v1", size=(32, 32), renderer="Pendulum-v1")
    with pytest.raises(ValueError, match="'test/Overwrite-v0' is registered already .*overwrite"):
        register_pixel_env("test/Overwrite-v0", "Acrobot-v1", size=(32, 32))
    register_pixel_env("test/Overwrite-v0", "Acrobot-v1", size=(32, 32), overwrite=True)
    assert gym.spec("test/Overwrite-v0").kwargs["base_env_id"] == "Acrobot-v1"


def test_a_dataset_of_another_base_env_is_refused_naming_both_ids():
    car = _tiny(action_space=gym.spaces.Discrete(3), env_id="ccmbrl/PixelMountainCar-v0")
    with pytest.raises(ValueError, match="recorded on 'MountainCar-v0'.*given for 'Acrobot-v1'"):
        check_dataset_env(car, "ccmbrl/PixelAcrobot-v1")
    check_dataset_env(car, "MountainCar-v0")  # the same base env: accepted
    check_dataset_env(_tiny(), "ccmbrl/PixelAcrobot-v1")  # data that names no env: accepted


# -- issue 17: one default world model -------------------------------------------------------------
def test_cli_train_builds_the_agents_default_model(capsys, tmp_path):
    pixel = gym.make(PENDULUM)
    assert default_model_name(pixel.observation_space) == "FrameAE"
    assert default_model_name(gym.make("Pendulum-v1").observation_space) == "MLP"
    out = tmp_path / "m.pt"
    runs = str(tmp_path / "runs")
    code = cli.main(["train", "--env", PENDULUM, "--n", "16", "--epochs", "1", "--batch-size",
                     "8", "--tensorboard-log", runs, "--out", str(out), "-q"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert type(WorldModel.load(out)).__name__ == "FrameAE"
    last = json.loads(capsys.readouterr().out.split("last epoch: ", 1)[1])
    assert last  # the run reported its last epoch
