"""ccmbrl.losses: ControllabilityLoss, both criteria and Jacobian sources, auto-β."""

import pytest
import torch

from ccmbrl.control import log_det_gramian, log_min_eig_gramian
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C, MODELS, WorldModel
from ccmbrl.models.nets import ConvWorldModel

# The E2C-family (conv encoder / decoder) models; MLP and FrameAE: tests/test_control_models.py
CONV_MODELS = sorted(n for n, c in MODELS.items() if issubclass(c, ConvWorldModel))

SMALL = (2, 16, 16)


def _setup(name, seed=0, **kw):
    torch.manual_seed(seed)
    model = MODELS[name](SMALL, 1, latent_dim=2, architecture="auto", **kw)  # the conv stacks
    batch = {
        "obs": torch.randint(0, 256, (6, *SMALL), dtype=torch.uint8),
        "next_obs": torch.randint(0, 256, (6, *SMALL), dtype=torch.uint8),
        "action": torch.rand(6, 1) * 2 - 1,
    }
    z = model.encode(batch["obs"]).loc
    return model, batch, z


@pytest.mark.parametrize("name", CONV_MODELS)
@pytest.mark.parametrize("criterion", ["log_det", "log_min_eig"])
@pytest.mark.parametrize("jacobian", [None, "autograd"])
def test_value_info_and_gradient(name, criterion, jacobian):
    model, batch, z = _setup(name)
    plugin = ControllabilityLoss(beta=0.7, criterion=criterion, jacobian=jacobian, eps=1e-6)
    loss, info = plugin(model, batch, z)
    A, B = (WorldModel.linearize if jacobian else type(model).linearize)(model, z, batch["action"])
    fn = log_det_gramian if criterion == "log_det" else log_min_eig_gramian
    expected = -0.7 * fn(A, B, eps=1e-6).mean()
    torch.testing.assert_close(loss, expected)
    assert set(info) == {
        "controllability/log_det_W",
        "controllability/log_min_eig_W",
        "controllability/beta",
    }
    assert info["controllability/beta"] == 0.7
    assert info["controllability/log_det_W"] == pytest.approx(
        log_det_gramian(A, B, eps=1e-6).mean().item(), rel=1e-5
    )
    loss.backward()
    # the regulariser reaches the transition and, through z, the encoder
    for part in (model.trans, model.encoder):
        g = [p.grad for p in part.parameters() if p.grad is not None]
        assert g and any(gi.abs().sum() > 0 for gi in g)


def test_jacobian_source_matters_for_e2c_heads():
    model, batch, z = _setup("E2C", jacobian="model")
    with torch.no_grad():
        model.trans[-1].weight.mul_(30.0)
    heads = ControllabilityLoss(beta=1.0)(model, batch, z)[0]
    auto = ControllabilityLoss(beta=1.0, jacobian="autograd")(model, batch, z)[0]
    assert abs(heads.item() - auto.item()) > 1e-3


def test_beta_zero_logs_without_graph():
    model, batch, z = _setup("E2C")
    loss, info = ControllabilityLoss(beta=0.0)(model, batch, z)
    assert loss.item() == 0.0 and not loss.requires_grad
    assert info["controllability/beta"] == 0.0 and "controllability/log_det_W" in info
    # the same numbers as the plugin at β > 0 reports with its graph
    _, with_graph = ControllabilityLoss(beta=0.5)(model, batch, z)
    for key in ("controllability/log_det_W", "controllability/log_min_eig_W"):
        assert info[key] == pytest.approx(with_graph[key], rel=1e-6)


def test_auto_beta_dual_ascent():
    model, batch, z = _setup("E2C")
    value = ControllabilityLoss(beta=0.0)(model, batch, z)[1]["controllability/log_det_W"]
    # target above the current value: β rises by η·(target − value) after each optimiser step
    up = ControllabilityLoss(beta="auto", target=value + 10.0, beta_lr=0.1)
    assert up.beta == 0.0
    _, info = up(model, batch, z)
    assert info["controllability/beta"] == 0.0  # the β used for this step is logged
    assert up.beta == 0.0  # the call itself leaves β alone: the update is after the step
    up.after_step(model)
    assert up.beta == pytest.approx(1.0, rel=1e-4)
    up.after_step(model)  # no new batch: nothing to update on
    assert up.beta == pytest.approx(1.0, rel=1e-4)
    up(model, batch, z)
    up.after_step(model)
    assert up.beta == pytest.approx(2.0, rel=1e-4)
    # target below: β falls and is clipped at 0
    down = ControllabilityLoss(beta="auto", target=value - 10.0, beta_lr=0.1, beta_init=0.5)
    down(model, batch, z)
    down.after_step(model)
    assert down.beta == 0.0
    capped = ControllabilityLoss(beta="auto", target=value + 1e6, beta_lr=1.0, beta_max=3.0)
    capped(model, batch, z)
    capped.after_step(model)
    assert capped.beta == 3.0
    assert "auto" in repr(up)
    fixed = ControllabilityLoss(beta=0.5)
    fixed(model, batch, z)
    fixed.after_step(model)
    assert fixed.beta == 0.5


def test_bad_input():
    with pytest.raises(ValueError, match="beta=-0.1"):
        ControllabilityLoss(beta=-0.1)
    with pytest.raises(ValueError, match="criterion"):
        ControllabilityLoss(criterion="trace")
    with pytest.raises(ValueError, match="jacobian"):
        ControllabilityLoss(jacobian="model")
    with pytest.raises(ValueError, match="target"):
        ControllabilityLoss(beta="auto")
    with pytest.raises(ValueError, match="'auto'"):
        ControllabilityLoss(beta="big")
    with pytest.raises(TypeError, match="beta"):
        ControllabilityLoss(beta=[1.0])
    with pytest.raises(ValueError, match="eps"):
        ControllabilityLoss(eps=-1.0)


def test_is_a_plain_plugin_on_any_model():
    model = E2C(
        SMALL, 2, latent_dim=3, transition_form="rank1", jacobian="autograd", architecture="auto"
    )
    batch = {
        "obs": torch.zeros(3, *SMALL, dtype=torch.uint8),
        "next_obs": torch.zeros(3, *SMALL, dtype=torch.uint8),
        "action": torch.zeros(3, 2),
    }
    _, info = model.loss(batch)
    loss, _ = ControllabilityLoss(beta=0.5)(model, batch, info["_z"])
    assert loss.dim() == 0 and torch.isfinite(loss)
