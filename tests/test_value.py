"""The learned terminal value: fitted Q-iteration on a model's latents, and the objective term."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from ccmbrl import experiment as xp
from ccmbrl.data import TransitionDataset
from ccmbrl.models import MLP
from ccmbrl.planning import LatentValue, ModelActionSpace, RewardObjective, fit_value
from ccmbrl.planning.value import candidate_actions, latent_transitions

GAMMA = 0.9
STEP = 0.25  # the chain's largest move per step


def chain(n: int = 4000, seed: int = 0) -> TransitionDataset:
    """A 1-D chain ``x' = x + STEP·a`` on [-1, 1], −1 per step, ending once ``x' >= 1``:
    the optimal value is ``−Σ_{k<T} γ^k`` with ``T = ceil((1 − x) / STEP)`` steps to go."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    nxt = np.clip(x + STEP * a, -1, 1)
    box = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    return TransitionDataset.from_tensors(
        obs=torch.as_tensor(x),
        action=torch.as_tensor(a),
        next_obs=torch.as_tensor(nxt),
        reward=torch.full((n,), -1.0),
        terminated=torch.as_tensor(nxt[:, 0] >= 1.0 - 1e-6),
        observation_space=box,
        action_space=box,
    )


def optimal(x: float) -> float:
    steps = int(np.ceil((1.0 - x) / STEP - 1e-9))
    return -sum(GAMMA**k for k in range(steps))


@pytest.fixture(scope="module")
def fitted():
    ds = chain(2000)
    model = MLP.for_spaces(ds.observation_space, ds.action_space)
    value, info = fit_value(model, ds, discount=GAMMA, steps=1500, tau=0.1, hidden=64, seed=0)
    return model, ds, value, info


def test_candidates_discrete_and_box():
    assert torch.equal(candidate_actions(ModelActionSpace(3, discrete=True)), torch.eye(3))
    c = candidate_actions(ModelActionSpace(2), n=9)
    assert c.shape == (9, 2)
    assert torch.equal(c[0], torch.zeros(2))  # the centre is always a candidate
    assert bool(((c >= -1) & (c <= 1)).all())
    assert torch.equal(c, candidate_actions(ModelActionSpace(2), n=9))  # fixed, not random
    with pytest.raises(ValueError, match="candidates=1"):
        candidate_actions(ModelActionSpace(1), n=1)


def test_value_learns_steps_to_go(fitted):
    _, _, value, info = fitted
    xs = [-0.9, -0.4, 0.2, 0.9]
    with torch.no_grad():
        v = value(torch.tensor(xs)[:, None]).numpy()
    assert np.all(np.diff(v) > 0), v  # nearer the end is worth more
    for x, got in zip(xs, v, strict=True):
        assert abs(got - optimal(x)) < 0.6, (x, got, optimal(x))
    assert info["value_min"] < info["value_mean"] < info["value_max"] <= 0.1
    assert info["td_loss"] < 0.1 and info["v_loss"] < 0.1
    z = torch.linspace(-1, 1, 41)[:, None]
    with torch.no_grad():  # the state-value network follows the exact max over the candidates
        assert (value(z) - value.max_q(z)).abs().max() < 0.3
        value.head = "max_q"
        assert torch.equal(value(z), value.max_q(z))
        value.head = "v"


def test_fit_is_seeded():
    ds = chain(800)
    model = MLP.for_spaces(ds.observation_space, ds.action_space)
    kw = dict(discount=GAMMA, steps=50, hidden=16, seed=3)
    a, _ = fit_value(model, ds, **kw)
    b, _ = fit_value(model, ds, **kw)
    z = torch.linspace(-1, 1, 7)[:, None]
    assert torch.equal(a(z), b(z))


def test_latent_transitions_of_a_state_model(fitted):
    model, ds, _, _ = fitted
    lt = latent_transitions(model, ds)
    assert torch.allclose(lt["obs"], torch.as_tensor(ds.obs))
    assert lt["action"].shape == (len(ds), 1) and lt["terminated"].dtype == torch.bool

    class Recurrent(MLP):  # plans from a belief it does not expose per transition
        is_recurrent = True

    with pytest.raises(TypeError, match="is recurrent"):
        latent_transitions(Recurrent.for_spaces(ds.observation_space, ds.action_space), ds)


def test_objective_adds_the_discounted_value_of_the_last_latent():
    class Flat:  # a reward head of zeros, no termination
        has_reward = True

        def reward(self, z, a, z_next):
            return torch.zeros(z.shape[:-1])

        def continuation(self, z, a, z_next):
            return None

    z = torch.randn(2, 3, 4, 5)
    a = torch.zeros(2, 3, 4, 1)
    start = torch.zeros(2, 5)
    obj = RewardObjective(Flat(), discount=0.5, terminal_value=lambda x: x.sum(-1))
    assert torch.allclose(obj(z, a, start=start), -(0.5**4) * z[:, :, -1].sum(-1))
    assert torch.equal(RewardObjective(Flat())(z, a, start=start), torch.zeros(2, 3))
    assert "terminal_value" in repr(obj)


def test_objective_value_counts_only_while_alive():
    class Ends:
        has_reward = True

        def reward(self, z, a, z_next):
            return torch.zeros(z.shape[:-1])

        def continuation(self, z, a, z_next):
            c = torch.ones(z.shape[:-1])
            c[0] = 0.0  # row 0 ends at its first step
            return c

    z, a = torch.ones(2, 1, 3, 2), torch.zeros(2, 1, 3, 1)
    cost = RewardObjective(Ends(), terminal_value=lambda x: x.sum(-1))(
        z, a, start=torch.zeros(2, 2)
    )
    assert cost.tolist() == [[0.0], [-2.0]]


def test_errors_name_the_value_and_the_fix():
    with pytest.raises(TypeError, match="terminal_value=3 is not callable"):
        RewardObjective(
            MLP.for_spaces(chain(10).observation_space, chain(10).action_space), terminal_value=3
        )
    with pytest.raises(ValueError, match=r"discount=1.0 must be in \(0, 1\)"):
        LatentValue(2, ModelActionSpace(1), discount=1.0)
    with pytest.raises(ValueError, match="head='q' is unknown"):
        LatentValue(2, ModelActionSpace(1), head="q")
    ds = chain(50)
    model = MLP.for_spaces(ds.observation_space, ds.action_space)
    no_reward = TransitionDataset.from_tensors(
        obs=torch.as_tensor(ds.obs),
        action=torch.as_tensor(ds.action),
        next_obs=torch.as_tensor(ds.next_obs),
        observation_space=ds.observation_space,
        action_space=ds.action_space,
    )
    with pytest.raises(ValueError, match="no rewards"):
        fit_value(model, no_reward)
    with pytest.raises(ValueError, match="steps=0"):
        fit_value(model, ds, steps=0)
    with pytest.raises(ValueError, match="tau=2"):
        fit_value(model, ds, tau=2)
    value, _ = fit_value(model, ds, steps=2, hidden=8)
    with pytest.raises(ValueError, match="latents of size 3"):
        value(torch.zeros(4, 3))


def test_bound_targets_clip_the_bootstrap_to_the_rewards_returns():
    """A value that starts at +1000 everywhere, where every reward is −1: bounded, the target
    bootstraps from the largest return −1 can add up to (−1, one step), not from +1000."""
    ds = chain(200)
    model = MLP.for_spaces(ds.observation_space, ds.action_space)

    def td_loss(bound: bool) -> float:
        value = LatentValue(1, ModelActionSpace(1), discount=GAMMA, hidden=8)
        for net in (value.q1, value.q2):
            torch.nn.init.zeros_(net[-1].weight)
            torch.nn.init.constant_(net[-1].bias, 1000.0)
        _, info = fit_value(model, ds, steps=1, lr=1e-12, value=value, bound_targets=bound)
        return info["td_loss"]

    # bounded: every target is −1 or −1 + γ·(−1), so each error is at least 1000 + 1
    assert td_loss(True) >= 2 * 1001.0**2
    # free: a living transition's target is −1 + γ·1000, an error of about 101
    assert td_loss(True) > 10 * td_loss(False)
    with pytest.raises(ValueError, match="bound_targets=1"):
        fit_value(model, ds, steps=1, bound_targets=1)


def test_value_spec_round_trip_and_errors():
    spec = xp.ExperimentSpec().override("value.steps=10")
    assert spec.value == xp.ValueSpec(steps=10)
    assert xp.ExperimentSpec.from_dict(spec.to_dict()).value == spec.value
    assert xp.ExperimentSpec().value is None
    with pytest.raises(ValueError, match="value.discount=1"):
        xp.ValueSpec(discount=1)
    with pytest.raises(ValueError, match="set value.steps instead"):
        xp.ValueSpec(kwargs={"steps": 3})
    with pytest.raises(ValueError, match="spec.value is None"):
        xp.fit_terminal_value(xp.ExperimentSpec(), None, None)


def test_controller_refuses_a_value_on_the_quadratic_cost():
    spec = xp.ExperimentSpec(
        env=xp.EnvSpec("ccmbrl/PixelPendulum-v1"),
        model=xp.ModelSpec("MLP", observation="state"),
        protocol=xp.ProtocolSpec(objective="quadratic"),
    )
    env = xp.make_env(spec)
    try:
        model = xp.build_model(spec, env)
        with pytest.raises(ValueError, match="protocol.objective=return"):
            xp.make_controller(spec, model, env, terminal_value=lambda z: z.sum(-1))
    finally:
        env.close()


def _agent(**kw):
    from ccmbrl.agents import MPCAgent

    return MPCAgent(
        "MLP",
        "MountainCar-v0",
        learning_starts=60,
        train_freq=60,
        n_epochs=1,
        horizon=4,
        planner_kwargs=dict(num_samples=16, num_elites=4, iterations=1),
        seed=0,
        **kw,
    )


def test_agent_learns_saves_and_loads_its_value(tmp_path):
    from ccmbrl.agents import MPCAgent

    agent = _agent(terminal_value=True, value_steps=20)
    assert agent.policy.value is not None and not bool(agent.policy.value.fitted)
    agent.learn(130)
    value = agent.policy.value
    assert bool(value.fitted)
    assert "terminal_value" in repr(agent.policy.cost)
    z = torch.randn(5, value.latent_dim)
    assert torch.isfinite(value(z)).all() and value(z).abs().sum() > 0
    agent.save(tmp_path / "a.zip")
    loaded = MPCAgent.load(tmp_path / "a.zip")
    assert loaded.terminal_value and loaded.value_steps == 20
    assert torch.equal(loaded.policy.value(z), value(z))
    assert loaded.value_kwargs == agent.value_kwargs
    env = gym.make("MountainCar-v0")
    obs, _ = env.reset(seed=1)
    assert agent.predict(obs, deterministic=True)[0] == loaded.predict(obs, deterministic=True)[0]


def test_agent_value_argument_errors():
    with pytest.raises(ValueError, match="terminal_value='yes' must be True or False"):
        _agent(terminal_value="yes")
    with pytest.raises(ValueError, match="value_steps=0 must be an integer >= 1"):
        _agent(terminal_value=True, value_steps=0)
    with pytest.raises(ValueError, match="objective='return'"):
        _agent(terminal_value=True, objective="quadratic")
    assert _agent().policy.value is None  # off by default: nothing to fit or save
    with pytest.raises(ValueError, match="'width', which is not a value option"):
        _agent(terminal_value=True, value_kwargs={"width": 8})
    with pytest.raises(ValueError, match="pass terminal_value=True as well"):
        _agent(value_kwargs={"hidden": 8})
    with pytest.raises(ValueError, match="value_kwargs=3 must be a dict"):
        _agent(terminal_value=True, value_kwargs=3)


def test_agent_value_kwargs_build_and_fit_the_value(tmp_path, monkeypatch):
    from ccmbrl.agents import MPCAgent
    from ccmbrl.agents import mpc as mpc_module

    kw = {"hidden": 16, "candidates": 4, "head": "max_q", "bound_targets": True, "tau": 0.5}
    agent = _agent(terminal_value=True, value_steps=5, value_kwargs=kw)
    value = agent.policy.value
    assert value.q1[0].out_features == 16 and value.head == "max_q"
    assert len(value.candidates) == 3  # MountainCar-v0 is Discrete(3): its one-hots
    calls = []

    def recorded(*args, **kwargs):
        calls.append(kwargs)
        return fit_value(*args, **kwargs)

    monkeypatch.setattr(mpc_module, "fit_value", recorded)
    agent.learn(130)
    # the fit's options reach every fit; the network's went into the value once, at its build
    assert calls and all(c["bound_targets"] is True and c["tau"] == 0.5 for c in calls)
    assert all("hidden" not in c and c["value"] is value for c in calls)
    z = torch.randn(8, value.latent_dim)
    agent.save(tmp_path / "a.zip")
    loaded = MPCAgent.load(tmp_path / "a.zip")
    assert loaded.value_kwargs == kw and loaded.policy.value.q1[0].out_features == 16
    assert torch.equal(loaded.policy.value(z), value(z))


def test_greedy_controller_moves_towards_the_end(fitted):
    from ccmbrl.evaluation import ValueController

    model, ds, value, _ = fitted
    ctrl = ValueController(
        model, value, ds.action_space, latent_fn=lambda o, info: torch.as_tensor(o)[None]
    )
    ctrl.reset(0)
    assert float(ctrl.act(np.array([0.0], np.float32), {})[0]) > 0.5  # push right, to x = 1
    assert torch.equal(value.best_action(torch.zeros(1, 1)), value.best_action(torch.zeros(1, 1)))
    with pytest.raises(TypeError, match="best_action"):
        ValueController(model, object(), ds.action_space)
