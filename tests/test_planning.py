"""Planners, QuadraticCost, make_planner, goals and horizons."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from ccmbrl.models.base import WorldModel, space_action_dim, to_model_action
from ccmbrl.planning import (
    CEM,
    ILQR,
    MPPI,
    PLANNERS,
    Planner,
    QuadraticCost,
    RandomShooting,
    StateOracle,
    default_horizon,
    goal_state_for,
    make_planner,
)

SMALL = {
    "random": {"num_samples": 300},
    "cem": {"num_samples": 100, "num_elites": 10, "iterations": 3},
    "icem": {"num_samples": 100, "num_elites": 10, "iterations": 3},
    "mppi": {"num_samples": 100, "temperature": 0.1},
    "ilqr": {"iterations": 5},
}
SAMPLERS = ["random", "cem", "icem", "mppi"]


def small(name, **kw):
    return make_planner(name, **{**SMALL[name], **kw})


class LinearModel(WorldModel):
    """z' = A z + B a: a tiny exact model for control tests."""

    def __init__(self, A, B):
        A, B = torch.as_tensor(A, dtype=torch.float32), torch.as_tensor(B, dtype=torch.float32)
        super().__init__((1, 4, 4), B.shape[1], A.shape[0])
        self.register_buffer("A", A)
        self.register_buffer("B", B)

    def transition(self, z, a):
        return z @ self.A.T + a @ self.B.T


class MLPModel(WorldModel):
    """A random nonlinear latent model (for shapes and determinism)."""

    def __init__(self, latent_dim=3, action_dim=1):
        super().__init__((1, 4, 4), action_dim, latent_dim)
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(latent_dim + action_dim, 16), nn.Tanh())
        self.head = nn.Linear(16, latent_dim)

    def transition(self, z, a):
        return z + 0.1 * self.head(self.net(torch.cat([z, a], -1)))


def model_for(space, n=3):
    return MLPModel(n, space_action_dim(space))


SPACES = {
    "box1": gym.spaces.Box(-2.0, 2.0, (1,), np.float32),
    "box2x1": gym.spaces.Box(np.array([[-1.0], [0.0]]), np.array([[1.0], [5.0]]), dtype=np.float32),
    "discrete": gym.spaces.Discrete(3, start=-1),
}


def cases():
    for name in PLANNERS:
        for key in SPACES:
            if not (name == "ilqr" and key == "discrete"):
                yield name, key


@pytest.mark.parametrize(("name", "key"), list(cases()))
def test_shapes_dtypes_and_bounds(name, key):
    space = SPACES[key]
    model = model_for(space)
    cost = QuadraticCost(torch.zeros(3))
    planner = small(name, horizon=4, seed=0)
    out = planner.plan(model, torch.randn(5, 3), cost, space)
    assert isinstance(out, np.ndarray)
    if key == "discrete":
        assert out.shape == (5,) and out.dtype == np.int64
    else:
        assert out.shape == (5, *space.shape) and out.dtype == space.dtype
    assert all(space.contains(row) for row in (out if key != "discrete" else out.tolist()))
    assert planner.solution.shape == (5, 4, space_action_dim(space))


@pytest.mark.parametrize(("name", "key"), list(cases()))
def test_same_seed_same_action_and_reset_reseeds(name, key):
    space = SPACES[key]
    model = model_for(space)
    cost = QuadraticCost(torch.ones(3))
    z = torch.randn(4, 3, generator=torch.Generator().manual_seed(1))
    p1, p2 = small(name, horizon=5, seed=3), small(name, horizon=5, seed=3)
    a1 = p1.plan(model, z, cost, space)
    np.testing.assert_array_equal(a1, p2.plan(model, z, cost, space))
    p1.plan(model, z, cost, space)
    p1.reset()
    np.testing.assert_array_equal(a1, p1.plan(model, z, cost, space))


@pytest.mark.parametrize("name", SAMPLERS)
def test_different_seeds_differ(name):
    space = SPACES["box1"]
    model, cost = model_for(space), QuadraticCost(torch.ones(3))
    z = torch.randn(8, 3)
    runs = [small(name, horizon=5, seed=s).plan(model, z, cost, space) for s in (0, 1)]
    assert not np.array_equal(*runs)


@pytest.mark.parametrize(("name", "key"), list(cases()))
def test_warm_start_shift_and_reset(name, key):
    space = SPACES[key]
    m = space_action_dim(space)
    kind = "discrete" if key == "discrete" else "box"
    model = model_for(space)
    planner = small(name, horizon=6, seed=0, warm_start=True)
    planner.plan(model, torch.randn(3, 3), QuadraticCost(torch.ones(3)), space)
    sol = planner.solution.clone()
    init = planner._initial(3, m, kind, model.device)
    torch.testing.assert_close(init[:, :-1], sol[:, 1:])
    torch.testing.assert_close(init[:, -1], sol[:, -1])
    default = planner._default(1, m, kind, model.device)[0]
    planner.reset(mask=[True, False, True])
    torch.testing.assert_close(planner.solution[1], sol[1])
    torch.testing.assert_close(planner.solution[0], default)
    torch.testing.assert_close(planner.solution[2], default)
    with pytest.raises(ValueError, match="rows"):
        planner.reset(mask=[True, False])
    planner.reset()
    assert planner.solution is None
    # A different batch size starts cold.
    torch.testing.assert_close(planner._initial(2, m, kind, model.device)[0], default)


@pytest.mark.parametrize("name", list(PLANNERS))
def test_warm_start_off_starts_cold(name):
    space = SPACES["box1"]
    model = model_for(space)
    planner = small(name, horizon=4, seed=0, warm_start=False)
    planner.plan(model, torch.randn(2, 3), QuadraticCost(torch.ones(3)), space)
    assert torch.equal(planner._initial(2, 1, "box", model.device), torch.zeros(2, 4, 1))


def drive(planner, model, z0, goal, space, steps, Q=1.0, R=0.001):
    cost = QuadraticCost(goal, Q=Q, R=R)
    z = torch.as_tensor(z0, dtype=torch.float32)[None]
    planner.reset()
    for _ in range(steps):
        a = planner.plan(model, z, cost, space)
        z = model.transition(z, to_model_action(space, a))
    return z[0]


@pytest.mark.parametrize("name", list(PLANNERS))
def test_drives_2d_linear_system_to_goal(name):
    space = gym.spaces.Box(-3.0, 3.0, (2,), np.float32)  # model space a ∈ [-1, 1]²
    model = LinearModel(torch.eye(2), 0.25 * torch.eye(2))
    goal = torch.tensor([0.5, -0.5])
    z = drive(small(name, horizon=5, seed=0), model, [-1.0, 1.0], goal, space, steps=20)
    assert torch.linalg.norm(z - goal) < 0.1, z


@pytest.mark.parametrize("name", list(PLANNERS))
def test_drives_double_integrator_to_rest(name):
    space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    model = LinearModel([[1.0, 0.1], [0.0, 1.0]], [[0.0], [0.1]])
    z = drive(small(name, horizon=15, seed=0), model, [1.0, 0.0], torch.zeros(2), space, 60)
    assert abs(float(z[0])) < 0.15 and abs(float(z[1])) < 0.3, z


@pytest.mark.parametrize("name", SAMPLERS)
def test_drives_discrete_system_to_goal(name):
    space = gym.spaces.Discrete(3, start=-1)  # one-hot (left, stay, right)
    model = LinearModel([[1.0]], [[-0.2, 0.0, 0.2]])
    z = drive(small(name, horizon=6, seed=0), model, [1.0], torch.zeros(1), space, 15)
    assert abs(float(z[0])) < 0.05, z


def test_cem_swings_the_gymnasium_pendulum_up():
    """The proof that planning controls: true dynamics + CEM swing the real env up and hold it."""
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    env.unwrapped.dt = 0.1  # the paper's dt: a horizon of 10 looks 1 s ahead
    oracle = StateOracle(env=env)
    cost = QuadraticCost(oracle.state_to_latent(goal_state_for("Pendulum-v1")), Q=[1, 1, 0.1])
    planner = CEM(200, 20, 5, horizon=default_horizon("Pendulum-v1", 0.1), seed=0)
    env.unwrapped.state = np.array([0.92 * np.pi, 0.0])
    in_goal = []
    for _ in range(60):
        z = oracle.state_to_latent(env.unwrapped.state.copy())[None]
        env.step(planner.plan(oracle, z, cost, env.action_space)[0])
        theta = (env.unwrapped.state[0] + np.pi) % (2 * np.pi) - np.pi
        in_goal.append(abs(theta) <= np.pi / 6)
    assert not any(in_goal[:5])  # it really started hanging down
    assert np.mean(in_goal[-15:]) == 1.0, in_goal


def test_ilqr_balances_the_oracle_pendulum():
    oracle = StateOracle("Pendulum-v1", dt=0.05)
    cost = QuadraticCost(oracle.state_to_latent(np.zeros(2)), Q=[1, 1, 0.1], R=0.01)
    planner = ILQR(5, horizon=10)
    # 0.25 rad: inside the region where 2 N·m can hold the pole (15 sin θ < 3 · 2).
    z = oracle.state_to_latent(np.array([0.25, 0.0]))[None]
    for _ in range(40):
        a = planner.plan(oracle, z, cost, oracle.action_space)
        z = oracle.transition(z, torch.as_tensor(a) / 2.0)
    assert abs(float(oracle.latent_to_state(z)[0, 0])) < 0.05


def test_cem_balances_the_oracle_cartpole():
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    oracle = StateOracle(env=env)
    # Weight the pole angle: over a 0.2 s horizon the cart's speed would otherwise dominate.
    goal = oracle.state_to_latent(goal_state_for("CartPole-v1"))
    cost = QuadraticCost(goal, Q=[0.01, 0.1, 100.0, 1.0], R=0.0)
    planner = CEM(100, 10, 3, horizon=10, seed=0)  # 100 steps need only 0.2 s ahead
    env.unwrapped.state = np.array([0.0, 0.0, 0.15, 0.0])
    for t in range(100):
        z = oracle.state_to_latent(env.unwrapped.state.copy())[None]
        _, _, terminated, _, _ = env.step(int(planner.plan(oracle, z, cost, env.action_space)[0]))
        assert not terminated, f"the pole fell at step {t}"


# -- QuadraticCost -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("Q", "R"),
    [(2.0, 0.5), ([1.0, 2.0, 3.0], [0.1, 0.2]), (np.diag([1.0, 2.0, 3.0]) + 0.1, np.eye(2))],
)
def test_quadratic_cost_values(Q, R):
    g = torch.tensor([0.1, -0.2, 0.3])
    cost = QuadraticCost(g, Q=Q, R=R)
    z, a = torch.randn(2, 4, 5, 3), torch.randn(2, 4, 5, 2)
    Qm = torch.as_tensor(np.asarray(Q, dtype=np.float32))
    Qm = Qm * torch.eye(3) if Qm.dim() == 0 else (torch.diag(Qm) if Qm.dim() == 1 else Qm)
    Rm = torch.as_tensor(np.asarray(R, dtype=np.float32))
    Rm = Rm * torch.eye(2) if Rm.dim() == 0 else (torch.diag(Rm) if Rm.dim() == 1 else Rm)
    dz = z - g
    expected = torch.einsum("bshi,ij,bshj->bs", dz, Qm, dz) + torch.einsum(
        "bshi,ij,bshj->bs", a, Rm, a
    )
    torch.testing.assert_close(cost(z, a), expected)
    # Exact iLQR derivatives agree with autograd on the same cost.
    zs, us = z[:, 0], a[:, 0]
    exact = cost.quadratize(zs, us)
    auto = ILQR._quadratize(lambda zz, aa: cost(zz, aa), zs, us)
    for e, f in zip(exact, auto):
        torch.testing.assert_close(e.expand_as(f), f, atol=1e-4, rtol=1e-4)


def test_quadratic_cost_batched_goals():
    goals = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    cost = QuadraticCost(goals, Q=1.0, R=0.0)
    z = torch.ones(2, 3, 4, 2)
    torch.testing.assert_close(
        cost(z, torch.zeros(2, 3, 4, 1)), torch.tensor([[8.0] * 3, [0.0] * 3])
    )
    with pytest.raises(ValueError, match="rows"):
        cost(torch.ones(3, 1, 1, 2), torch.zeros(3, 1, 1, 1))


def test_quadratic_cost_bad_input():
    with pytest.raises(ValueError, match="goal_latent"):
        QuadraticCost(np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match="square"):
        QuadraticCost(np.zeros(2), Q=np.ones((2, 3)))
    with pytest.raises(ValueError, match="non-negative"):
        QuadraticCost(np.zeros(2), R=-1.0)
    with pytest.raises(ValueError, match="size"):
        QuadraticCost(np.zeros(2))(torch.zeros(1, 1, 1, 3), torch.zeros(1, 1, 1, 1))


# -- bad input -----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(PLANNERS))
def test_unsupported_spaces(name):
    model = MLPModel(3, 2)
    cost = QuadraticCost(torch.zeros(3))
    with pytest.raises(TypeError, match="not supported"):
        small(name).plan(model, torch.zeros(1, 3), cost, gym.spaces.MultiDiscrete([2, 2]))
    with pytest.raises(ValueError, match="unbounded"):
        small(name).plan(model, torch.zeros(1, 3), cost, gym.spaces.Box(-np.inf, np.inf, (2,)))


def test_ilqr_refuses_discrete():
    with pytest.raises(TypeError, match="Discrete"):
        ILQR().plan(
            MLPModel(3, 2), torch.zeros(1, 3), QuadraticCost(torch.zeros(3)), gym.spaces.Discrete(2)
        )


@pytest.mark.parametrize("name", list(PLANNERS))
def test_bad_latents_and_mismatched_model(name):
    space = SPACES["box1"]
    model, cost, planner = model_for(space), QuadraticCost(torch.zeros(3)), small(name)
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        planner.plan(model, torch.zeros(3), cost, space)
    with pytest.raises(ValueError, match="NaN"):
        planner.plan(model, torch.full((1, 3), float("nan")), cost, space)
    with pytest.raises(ValueError, match="action_dim"):
        planner.plan(model, torch.zeros(1, 3), cost, gym.spaces.Box(-1, 1, (2,), np.float32))
    bad_cost = lambda z, a: z.sum(-1)  # forgot to sum over the horizon
    if name != "ilqr":
        with pytest.raises(ValueError, match="cost returned shape"):
            planner.plan(model, torch.zeros(1, 3), bad_cost, space)


def test_make_planner():
    assert isinstance(make_planner("random"), RandomShooting)
    assert isinstance(make_planner("CEM", num_samples=20, num_elites=2), CEM)
    assert isinstance(make_planner("mppi"), MPPI)
    p = make_planner("ilqr", horizon=7)
    assert isinstance(p, ILQR) and isinstance(p, Planner) and p.horizon == 7
    assert make_planner(p) is p
    with pytest.raises(ValueError, match="unknown planner 'powell'"):
        make_planner("powell")
    with pytest.raises(TypeError, match="num_sample"):
        make_planner("cem", num_sample=3)
    with pytest.raises(TypeError, match="instance"):
        make_planner(p, horizon=3)
    with pytest.raises(ValueError, match="num_elites"):
        CEM(10, 20)
    with pytest.raises(ValueError, match="horizon"):
        CEM(horizon=0)


def test_goals_and_horizons():
    np.testing.assert_array_equal(goal_state_for("Pendulum-v1"), np.zeros(2))
    np.testing.assert_array_equal(goal_state_for("CartPole-v1"), np.zeros(4))
    # 2 s ahead for the pendulum (docs/planners.md), 1 s for the cart-pole
    assert default_horizon("Pendulum-v1") == 40
    assert default_horizon("Pendulum-v1", 0.05) == 40
    assert default_horizon("Pendulum-v1", 0.1) == 20
    assert default_horizon("CartPole-v1") == 50
    assert default_horizon("CartPole-v1", 0.01) == 100
    assert default_horizon("MountainCarContinuous-v0") == 80  # the flag is 66 steps away
    with pytest.raises(ValueError, match="NoSuchEnv"):
        goal_state_for("NoSuchEnv-v0")
    with pytest.raises(ValueError, match="dt"):
        default_horizon("Pendulum-v1", 0.0)


def test_quadratic_cost_is_a_module_with_state():
    cost = QuadraticCost(np.zeros(2), Q=[1.0, 2.0], R=0.5)
    assert set(cost.state_dict()) == {"goal", "Q", "R"}
    clone = QuadraticCost(np.ones(2), Q=[0.0, 0.0], R=0.0)  # same shapes, other values
    clone.load_state_dict(cost.state_dict())
    z, a = torch.randn(1, 2, 3, 2), torch.randn(1, 2, 3, 1)
    torch.testing.assert_close(clone(z, a), cost(z, a))
