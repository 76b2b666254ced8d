"""ccmbrl.models: the WorldModel interface over every registered model, E2C specifics, save/load."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from ccmbrl.models import AE, E2C, MODELS, WorldModel, model_class, register_model
from ccmbrl.models.nets import ConvWorldModel

# The E2C-family (conv encoder / decoder) models; MLP and FrameAE: tests/test_control_models.py
CONV_MODELS = sorted(n for n, c in MODELS.items() if issubclass(c, ConvWorldModel))
# their conv stacks, chosen by image size (E2C's default is the frame code, tested below)
CONV = {"architecture": "auto"}

SMALL = (2, 16, 16)  # generic architecture, fast


def _batch(obs_shape, m, b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 256, (b, *obs_shape), dtype=torch.uint8, generator=g)
    nxt = torch.randint(0, 256, (b, *obs_shape), dtype=torch.uint8, generator=g)
    return {"obs": obs, "next_obs": nxt, "action": torch.rand(b, m, generator=g) * 2 - 1}


def _fd_jacobians(model, z, a, h=1e-5):
    """Central finite differences of model.transition in float64."""
    n, m = z.shape[-1], a.shape[-1]
    A, B = torch.zeros(n, n, dtype=torch.float64), torch.zeros(n, m, dtype=torch.float64)
    for j in range(n):
        dz = torch.zeros(n, dtype=torch.float64)
        dz[j] = h
        A[:, j] = (model.transition(z + dz, a) - model.transition(z - dz, a)) / (2 * h)
    for j in range(m):
        da = torch.zeros(m, dtype=torch.float64)
        da[j] = h
        B[:, j] = (model.transition(z, a + da) - model.transition(z, a - da)) / (2 * h)
    return A, B


def test_registry_has_both_models():
    assert MODELS["E2C"] is E2C and MODELS["AE"] is AE
    assert model_class("AE") is AE
    with pytest.raises(ValueError, match="unknown world model"):
        model_class("Nope")
    with pytest.raises(TypeError, match="not a WorldModel"):
        register_model(dict)


@pytest.mark.parametrize("name", CONV_MODELS)
@pytest.mark.parametrize(
    "obs_shape,arch,n",
    [((2, 48, 48), "pendulum", 2), ((2, 80, 80), "cartpole", 4), ((3, 20, 28), "generic", 4)],
)
def test_interface_shapes_and_presets(name, obs_shape, arch, n):
    torch.manual_seed(0)
    model = MODELS[name](obs_shape, 1, **CONV)
    assert isinstance(model, WorldModel)
    assert model.architecture == arch and model.latent_dim == n
    assert model.obs_shape == obs_shape and model.action_dim == 1
    batch = _batch(obs_shape, 1, b=3)
    q = model.encode(batch["obs"])
    assert isinstance(q, torch.distributions.Normal) and q.loc.shape == (3, n)
    # uint8 and its float equivalent encode identically; extra leading dims are kept
    torch.testing.assert_close(q.loc, model.encode(batch["obs"].float() / 255).loc)
    assert model.encode(batch["obs"].reshape(1, 3, *obs_shape)).loc.shape == (1, 3, n)
    x = model.decode(q.loc)
    assert x.shape == (3, *obs_shape) and x.min() >= 0 and x.max() <= 1
    assert model.transition(q.loc, batch["action"]).shape == (3, n)
    A, B = model.linearize(q.loc, batch["action"])
    assert A.shape == (3, n, n) and B.shape == (3, n, 1)


@pytest.mark.parametrize("name", CONV_MODELS)
def test_loss_reports_every_term_and_z(name):
    torch.manual_seed(0)
    model = MODELS[name](SMALL, 2, **CONV)
    loss, info = model.loss(_batch(SMALL, 2, b=5))
    assert loss.dim() == 0 and torch.isfinite(loss)
    z = info.pop("_z")
    assert z.shape == (5, model.latent_dim) and z.requires_grad
    assert {"train/recon_bce", "train/pred_bce", "train/model_loss"} <= set(info)
    assert all(isinstance(v, float) and np.isfinite(v) for v in info.values())
    assert info["train/model_loss"] == pytest.approx(loss.item(), rel=1e-5)
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("architecture", ["auto", "frames"])
def test_e2c_loss_terms(architecture):
    torch.manual_seed(0)
    model = E2C(SMALL, 1, lam=0.45, architecture=architecture)
    _, info = model.loss(_batch(SMALL, 1))
    assert {"train/kl", "train/kl_transition"} <= set(info)
    assert info["train/kl"] >= 0 and info["train/kl_transition"] >= -1e-4
    total = info["train/recon_bce"] + info["train/pred_bce"] + info["train/kl"]
    total += 0.45 * info["train/kl_transition"]
    assert info["train/model_loss"] == pytest.approx(total, rel=1e-4)


@pytest.mark.parametrize("name", CONV_MODELS)
def test_default_autograd_linearize_matches_finite_differences(name):
    torch.manual_seed(0)
    model = MODELS[name](SMALL, 2, latent_dim=3, **CONV).double()
    z, a = torch.randn(3, dtype=torch.float64), torch.randn(2, dtype=torch.float64)
    A, B = WorldModel.linearize(model, z, a)
    A_fd, B_fd = _fd_jacobians(model, z, a)
    torch.testing.assert_close(A, A_fd, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(B, B_fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("form", ["full", "rank1"])
def test_e2c_jacobian_sources(form):
    torch.manual_seed(0)
    model = E2C(SMALL, 1, latent_dim=3, transition_form=form, jacobian="model", **CONV).double()
    with torch.no_grad():  # make A(z) clearly depend on z
        model.trans[-1].weight.mul_(20.0)
    z, a = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 1, dtype=torch.float64)
    A_head, B_head, _ = model.dynamics(z)
    A, B = model.linearize(z, a)
    torch.testing.assert_close(A, A_head)
    torch.testing.assert_close(B, B_head)
    if form == "rank1":  # A - I = v rᵀ has rank one
        assert (torch.linalg.matrix_rank(A - torch.eye(3, dtype=torch.float64)) <= 1).all()
    model.jacobian = "autograd"
    A_auto, B_auto = model.linearize(z, a)
    A_fd, B_fd = _fd_jacobians(model, z[0], a[0])
    torch.testing.assert_close(A_auto[0], A_fd, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(B_auto[0], B_fd, rtol=1e-5, atol=1e-6)
    # the heads are not the true Jacobian when A, B depend on z
    assert (A_auto - A_head).abs().max() > 1e-3


@pytest.mark.parametrize("name", CONV_MODELS)
def test_save_load_roundtrip(name, tmp_path):
    torch.manual_seed(0)
    kw = {"transition_form": "rank1", "jacobian": "autograd", "lam": 1.0} if name == "E2C" else {}
    model = MODELS[name](SMALL, 2, latent_dim=3, **kw, **CONV)
    path = model.save(tmp_path / "sub" / "model")
    assert path.name == "model.pt" and path.is_file()
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]  # no temporary file left
    payload = torch.load(path, weights_only=True)  # nothing but tensors and strings
    assert payload["class"] == name
    for loaded in (WorldModel.load(tmp_path / "sub" / "model"), MODELS[name].load(path)):
        assert type(loaded) is type(model) and loaded.config() == model.config()
        batch = _batch(SMALL, 2)
        torch.testing.assert_close(loaded.encode(batch["obs"]).loc, model.encode(batch["obs"]).loc)
    other = AE if name == "E2C" else E2C
    with pytest.raises(TypeError, match="load it with WorldModel.load"):
        other.load(path)
    with pytest.raises(FileNotFoundError):
        WorldModel.load(tmp_path / "missing")


class _PixelEnv(gym.Env):
    def __init__(self, shape, action_space):
        self.observation_space = gym.spaces.Box(0, 255, shape, np.uint8)
        self.action_space = action_space


@pytest.mark.parametrize("name", CONV_MODELS)
def test_for_spaces_and_for_env(name):
    cls = MODELS[name]
    box = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    m = cls.for_spaces(gym.spaces.Box(0, 255, (2, 48, 48), np.uint8), box, **CONV)
    assert (m.architecture, m.latent_dim, m.action_dim) == ("pendulum", 2, 1)
    m = cls.for_env(_PixelEnv((2, 80, 80), gym.spaces.Discrete(2)), **CONV)
    assert (m.architecture, m.latent_dim, m.action_dim) == ("cartpole", 4, 2)
    m = cls.for_env(_PixelEnv((2, 48, 48), box), latent_dim=3, **CONV)
    assert m.latent_dim == 3
    with pytest.raises(ValueError, match="image Box"):
        cls.for_spaces(gym.spaces.Box(-1, 1, (3,)), box, **CONV)


def test_for_env_id():
    model = E2C.for_env("ccmbrl/PixelPendulum-v1", **CONV)
    assert model.obs_shape == (2, 48, 48) and model.latent_dim == 2 and model.action_dim == 1
    assert model.lam == 0.45 and model.architecture == "pendulum"


def test_e2c_defaults_are_the_frame_code_and_the_paper_is_one_option_away(tmp_path):
    from ccmbrl.recipes import Stage

    model = E2C.for_env("ccmbrl/PixelPendulum-v1")
    assert (model.architecture, model.transition_gradient, model.posterior_std) == (
        "frames", "stop", 0.05,
    )  # fmt: skip
    assert (model.latent_dim, model.frames.velocity_scale) == (3, 1.0)
    assert model.recipe_stages() == [Stage("model", 15, 128, 1e-3)]
    paper = E2C.for_env("ccmbrl/PixelPendulum-v1", architecture="auto")
    assert (paper.architecture, paper.transition_gradient, paper.posterior_std) == (
        "pendulum", "joint", None,
    )  # fmt: skip
    assert paper.recipe_stages() == [Stage("model", 10, 32, 2e-3)]
    # a file names its resolved settings: it loads as the same model whatever the defaults
    for m in (model, paper):
        cfg = WorldModel.load(m.save(tmp_path / m.architecture)).config()
        assert cfg == m.config() and cfg["transition_gradient"] == m.transition_gradient
    with pytest.raises(ValueError, match="posterior_std=0.1 needs architecture='frames'"):
        E2C(SMALL, 1, architecture="auto", posterior_std=0.1)
    with pytest.raises(ValueError, match="posterior_std='fixed' must be"):
        E2C(SMALL, 1, posterior_std="fixed")


@pytest.mark.parametrize("name", CONV_MODELS)
def test_bad_input(name):
    cls = MODELS[name]
    model = cls(SMALL, 1)
    with pytest.raises(ValueError, match="obs_shape"):
        model.encode(torch.zeros(2, 2, 8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match="NaN"):
        model.encode(torch.full((2, *SMALL), float("nan")))
    with pytest.raises(ValueError, match="architecture"):
        cls(SMALL, 1, architecture="resnet")
    with pytest.raises(ValueError, match="divisible by 8"):
        cls((2, 20, 20), 1, architecture="cartpole")


def test_e2c_frames_architecture_is_frameae_code_under_e2c_objective(tmp_path):
    torch.manual_seed(0)
    env = gym.make("ccmbrl/PixelPendulum-v1")
    # the pendulum's layout: a rotor; here with a learned posterior spread
    model = E2C.for_env(env, architecture="frames", posterior_std=None)
    assert (model.latent_dim, model.frames.circle, model.frames.velocity) == (3, True, "angle")
    assert E2C.for_env(env, **CONV).architecture == "pendulum"  # the conv stack: no layout
    batch = _batch(env.observation_space.shape, 1, b=6)
    q = model.encode(batch["obs"])
    # the posterior mean is the frame code; one learned standard deviation per dimension
    torch.testing.assert_close(q.loc, model.frames.encode(batch["obs"]).mean)
    torch.testing.assert_close(q.scale, torch.exp(model.log_std).expand(6, 3))
    e = model.encode_frames(batch["obs"][:, -1])
    torch.testing.assert_close(e, q.loc[:, :2])
    assert model.decode(q.loc).shape == (6, *env.observation_space.shape)
    loss, info = model.loss(batch)
    loss.backward()
    assert all(p.grad is not None for p in model.frames.encoder.parameters())
    assert model.log_std.grad is not None and model.trans[0].weight.grad is not None
    loaded = WorldModel.load(model.save(tmp_path / "frames"))
    assert loaded.config() == model.config() and loaded.config()["circle"] is True
    torch.testing.assert_close(loaded.encode(batch["obs"]).loc, q.loc)
    flat = E2C.for_env(env, architecture="frames", position_dim=4)  # the caller's layout wins
    assert (flat.latent_dim, flat.frames.circle) == (8, False)
    with pytest.raises(ValueError, match="latent_dim=2 must be 3 for architecture='frames'"):
        E2C.for_env(env, architecture="frames", latent_dim=2)
    with pytest.raises(TypeError, match="encode_frames needs architecture='frames'"):
        E2C(SMALL, 1, **CONV).encode_frames(batch["obs"][:, -1])
    fixed = E2C.for_env(env, architecture="frames", posterior_std=0.05)
    assert "log_std" not in dict(fixed.named_parameters())  # a constant, not trained
    torch.testing.assert_close(fixed.encode(batch["obs"]).scale, torch.full((6, 3), 0.05))
    assert WorldModel.load(fixed.save(tmp_path / "fixed")).config()["posterior_std"] == 0.05
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="posterior_std="):
            E2C.for_env(env, architecture="frames", posterior_std=bad)


@pytest.mark.parametrize("gradient", ["joint", "stop"])
def test_e2c_transition_gradient_decides_whether_the_transition_terms_train_the_encoder(gradient):
    batch = _batch(SMALL, 1, b=6)

    def encoder_grads(lam):
        torch.manual_seed(0)
        model = E2C(SMALL, 1, architecture="frames", lam=lam, transition_gradient=gradient)
        torch.manual_seed(1)  # the same posterior noise for both λ
        model.loss(batch)[0].backward()
        return torch.cat([p.grad.flatten() for p in model.frames.encoder.parameters()])

    same = torch.allclose(encoder_grads(0.0), encoder_grads(100.0))
    assert same is (gradient == "stop")


def test_e2c_frames_regulariser_reaches_the_encoder_even_with_stopped_transition_terms():
    from ccmbrl.losses import ControllabilityLoss

    torch.manual_seed(0)
    model = E2C(SMALL, 1, architecture="frames", transition_gradient="stop", posterior_std=0.05)
    batch = _batch(SMALL, 1, b=6)
    _, info = model.loss(batch)
    penalty, _ = ControllabilityLoss(beta=1.0)(model, batch, info["_z"])
    penalty.backward()  # the regulariser alone: through A(z), B(z) at the encoder's means
    grads = [p.grad for p in model.frames.encoder.parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_e2c_bad_options():
    with pytest.raises(ValueError, match="transition_form"):
        E2C(SMALL, 1, transition_form="diag")
    with pytest.raises(ValueError, match="jacobian"):
        E2C(SMALL, 1, jacobian="numeric")
    with pytest.raises(ValueError, match="lam"):
        E2C(SMALL, 1, lam=-1.0)
    with pytest.raises(ValueError, match="transition_gradient='none' is unknown"):
        E2C(SMALL, 1, transition_gradient="none")


def test_decode_is_optional_and_every_built_in_model_has_a_decoder():
    from ccmbrl.models import FrameAE

    for name in CONV_MODELS:
        assert MODELS[name](SMALL, 1).has_decoder
    assert FrameAE(SMALL, 1).has_decoder and MODELS["MLP"]((3,), 1).has_decoder

    class Encoder(WorldModel):  # encode / transition / loss only
        def transition(self, z, a):
            return z

    model = Encoder(SMALL, 1, 2)
    assert not model.has_decoder
    with pytest.raises(NotImplementedError, match="Encoder has no decoder"):
        model.decode(torch.zeros(1, 2))


def test_recipe_stages_follow_train_defaults():
    from ccmbrl.models import FrameAE
    from ccmbrl.recipes import Stage

    assert E2C(SMALL, 1).recipe_stages() == [Stage("model", 15, 128, 1e-3)]
    assert E2C(SMALL, 1, **CONV).recipe_stages() == [Stage("model", 10, 32, 2e-3)]
    model = FrameAE(SMALL, 1)
    assert model.recipe_stages() == [
        Stage("model", 15, 128, 1e-3, plugins=False),
        Stage("dynamics", 60, 256, 1e-3, fit_kwargs=False, method="fit_dynamics"),
    ]
    assert [s.epochs for s in model.recipe_stages(refit=True)] == [15, 100]
    # refits continue the latent dynamics' weights unless the recipe says to start afresh
    assert not any(s.reinit for s in model.recipe_stages(refit=True))

    class Fresh(FrameAE):
        train_defaults = {**FrameAE.train_defaults, "refit_dynamics_reinit": True}

    assert [s.reinit for s in Fresh(SMALL, 1).recipe_stages(refit=True)] == [False, True]
    assert not any(s.reinit for s in Fresh(SMALL, 1).recipe_stages())  # nothing to reset yet
    with pytest.raises(TypeError):  # the base class's defaults are read-only
        WorldModel.train_defaults["epochs"] = 1
