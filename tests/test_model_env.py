"""The model-environment seam (issue 19) and the regression record it was refactored against.

``EXPECTED`` holds the first actions of three consecutive plan calls (cold start, then warm
starts) from fixed latents, for every planner in ``PLANNERS`` on three worlds, recorded with the
code *before* planners became optimisers over a cost function: the refactor must not move a
number (bit-identical, checked to 1e-6).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from ccmbrl.models import MLP
from ccmbrl.planning import QuadraticCost, RewardObjective, StateOracle, make_planner

BUDGET = {
    "random": {"num_samples": 64},
    "cem": {"num_samples": 32, "num_elites": 4, "iterations": 2},
    "icem": {"num_samples": 32, "num_elites": 4, "iterations": 2},
    "mppi": {"num_samples": 32, "iterations": 2},
    "ilqr": {"iterations": 3},
}


def mlp_world():
    torch.manual_seed(0)
    model = MLP((3,), 1, hidden=16, layers=1, termination=True).eval()
    z = torch.tensor([[0.5, -0.3, 1.0], [-1.0, 0.2, 0.0]])
    return model, gym.spaces.Box(-2.0, 2.0, (1,), np.float32), z


def pendulum():
    oracle = StateOracle("Pendulum-v1", dt=0.1)
    z = oracle.state_to_latent(np.array([[0.9 * np.pi, 0.0], [-2.5, 1.0]]))
    return oracle, oracle.action_space, z


def cartpole():
    oracle = StateOracle("CartPole-v1")
    z = oracle.state_to_latent(np.array([[0.0, 0.1, 0.05, -0.1], [0.2, 0.0, -0.1, 0.2]]))
    return oracle, oracle.action_space, z


def balance():
    oracle = StateOracle("Pendulum-v1", dt=0.05)
    z = oracle.state_to_latent(np.array([[0.3, 0.0], [-0.2, 0.5]]))
    return oracle, oracle.action_space, z


WORLDS = {"mlp": mlp_world, "pendulum": pendulum, "cartpole": cartpole, "balance": balance}


def objective(world, name, model, z):
    if name == "return":
        return RewardObjective(model)
    goal = (
        torch.tensor([1.0, 0.0, 0.0])
        if world in ("pendulum", "balance")
        else torch.zeros(z.shape[1])
    )
    R = 0.5 if world == "balance" else 0.01
    return QuadraticCost(goal, Q=[1.0] * (z.shape[1] - 1) + [0.1], R=R)


#: (world, objective, planner) -> first env actions of 3 consecutive calls × 2 rows
EXPECTED = {
    ("mlp", "return", "random"): [
        [-1.8717041015625, -1.9225866794586182],
        [-1.2167792320251465, -1.98868727684021],
        [-1.7018053531646729, -1.8977477550506592],
    ],
    ("mlp", "return", "cem"): [
        [-1.7833399772644043, -1.734965443611145],
        [-1.9875236749649048, -1.940208911895752],
        [-1.9771851301193237, -1.994999647140503],
    ],
    ("mlp", "return", "icem"): [
        [-1.2914165258407593, -2.0],
        [-2.0, -1.8079423904418945],
        [-1.9778798818588257, -2.0],
    ],
    ("mlp", "return", "mppi"): [
        [-1.1886988878250122, -1.2819277048110962],
        [-1.5991414785385132, -1.4081952571868896],
        [-1.6138854026794434, -1.7940051555633545],
    ],
    ("mlp", "quadratic", "random"): [
        [1.2791213989257812, 0.7824852466583252],
        [1.6736161708831787, 1.5103352069854736],
        [1.9653141498565674, 1.9992296695709229],
    ],
    ("mlp", "quadratic", "cem"): [
        [1.590409278869629, 1.8312525749206543],
        [1.9652132987976074, 1.9942364692687988],
        [1.9964368343353271, 1.9120049476623535],
    ],
    ("mlp", "quadratic", "icem"): [[1.8516924381256104, 2.0], [2.0, 2.0], [2.0, 1.877878189086914]],
    ("mlp", "quadratic", "mppi"): [
        [1.999274730682373, 2.0],
        [1.995206594467163, 1.9999980926513672],
        [1.9835083484649658, 1.9999990463256836],
    ],
    ("mlp", "quadratic", "ilqr"): [[2.0, 2.0], [2.0, 2.0], [2.0, 2.0]],
    ("pendulum", "return", "random"): [
        [-1.8717041015625, 1.6586580276489258],
        [-1.2167792320251465, 1.0768868923187256],
        [-1.7018053531646729, 1.1111373901367188],
    ],
    ("pendulum", "return", "cem"): [
        [-1.7571825981140137, 1.84201979637146],
        [-1.9961494207382202, 1.99538254737854],
        [-1.9749810695648193, 1.9722723960876465],
    ],
    ("pendulum", "return", "icem"): [
        [-1.2914165258407593, 1.3288993835449219],
        [-1.9259599447250366, 2.0],
        [-1.9460383653640747, 1.9114809036254883],
    ],
    ("pendulum", "return", "mppi"): [
        [-1.9981971979141235, 1.999525785446167],
        [-1.9999998807907104, 1.9981646537780762],
        [-1.9990147352218628, 1.995582103729248],
    ],
    ("pendulum", "quadratic", "random"): [
        [-0.9462907314300537, 0.7824852466583252],
        [-1.2167792320251465, 1.5103352069854736],
        [-1.1348185539245605, 1.9992296695709229],
    ],
    ("pendulum", "quadratic", "cem"): [
        [-1.7989501953125, 1.7827863693237305],
        [-1.981537103652954, 1.9820845127105713],
        [-1.9541066884994507, 1.895207405090332],
    ],
    ("pendulum", "quadratic", "icem"): [
        [-0.9718565940856934, 2.0],
        [-1.7729755640029907, 1.4189975261688232],
        [-2.0, 1.9987504482269287],
    ],
    ("pendulum", "quadratic", "mppi"): [
        [-1.8142263889312744, 1.9996733665466309],
        [-1.962175726890564, 1.9980535507202148],
        [-1.8881502151489258, 1.9154436588287354],
    ],
    ("pendulum", "quadratic", "ilqr"): [[-2.0, 2.0], [-2.0, 2.0], [-2.0, 2.0]],
    ("cartpole", "return", "random"): [[1, 1], [1, 1], [0, 0]],
    ("cartpole", "return", "cem"): [[1, 0], [1, 0], [1, 1]],
    ("cartpole", "return", "icem"): [[0, 0], [0, 0], [0, 0]],
    ("cartpole", "return", "mppi"): [[1, 1], [1, 0], [0, 0]],
    ("cartpole", "quadratic", "random"): [[0, 0], [0, 0], [0, 0]],
    ("cartpole", "quadratic", "cem"): [[0, 0], [1, 0], [0, 1]],
    ("cartpole", "quadratic", "icem"): [[0, 0], [0, 0], [0, 0]],
    ("cartpole", "quadratic", "mppi"): [[0, 1], [0, 0], [0, 1]],
    ("balance", "return", "random"): [
        [-1.8717041015625, 0.0],
        [-1.2167792320251465, 0.0],
        [-1.7018053531646729, 0.0],
    ],
    ("balance", "return", "cem"): [
        [-1.7664551734924316, 0.03701448440551758],
        [-1.9936579465866089, 0.22673392295837402],
        [-1.972591757774353, -0.03039252758026123],
    ],
    ("balance", "return", "icem"): [
        [-1.2914165258407593, 0.230576753616333],
        [-1.8078254461288452, -0.021404147148132324],
        [-1.9460383653640747, 0.18290376663208008],
    ],
    ("balance", "return", "mppi"): [
        [-1.4433355331420898, 0.9172866344451904],
        [-1.7303335666656494, 0.5089969635009766],
        [-1.7040935754776, -0.5011296272277832],
    ],
    ("balance", "quadratic", "random"): [
        [-0.01488804817199707, 0.0],
        [-0.8547046184539795, 0.0],
        [-0.16026711463928223, 0.0],
    ],
    ("balance", "quadratic", "cem"): [
        [-0.47154319286346436, 0.22429394721984863],
        [-0.38831067085266113, 0.389202356338501],
        [-0.8747888803482056, 0.10174703598022461],
    ],
    ("balance", "quadratic", "icem"): [
        [-0.3611506223678589, 0.0],
        [-0.5077693462371826, 0.0],
        [-0.6462887525558472, 0.0],
    ],
    ("balance", "quadratic", "mppi"): [
        [-0.12783348560333252, 0.021809101104736328],
        [-0.2884995937347412, 0.07938599586486816],
        [-0.315460205078125, 0.15266680717468262],
    ],
    ("balance", "quadratic", "ilqr"): [
        [-0.7026467323303223, 0.09044384956359863],
        [-0.7026524543762207, 0.09054923057556152],
        [-0.7026524543762207, 0.09054923057556152],
    ],
}
#: MPCPolicy on the MLP world (iCEM), predict with episode_start all True, then twice False
EXPECTED_POLICY = {
    ("policy", "auto"): [
        [-1.2914165258407593, -2.0],
        [-2.0, -1.8079423904418945],
        [-1.9778798818588257, -2.0],
    ],
    ("policy", "quadratic"): [[1.8516924381256104, 2.0], [2.0, 2.0], [2.0, 1.877878189086914]],
}


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize(("world", "obj", "name"), list(EXPECTED))
def test_planner_plan_keeps_the_recorded_actions(world, obj, name):
    model, space, z = WORLDS[world]()
    cost = objective(world, obj, model, z)
    planner = make_planner(name, horizon=5, seed=0, **BUDGET[name])
    got = np.stack([planner.plan(model, z, cost, space) for _ in range(3)]).reshape(3, 2, -1)
    np.testing.assert_allclose(got[..., 0], EXPECTED[(world, obj, name)], rtol=0, atol=1e-6)


@pytest.mark.parametrize("obj", ["auto", "quadratic"])
def test_mpc_policy_keeps_the_recorded_actions(obj):
    from ccmbrl.agents import MPCPolicy

    model, space, z = mlp_world()
    policy = MPCPolicy(
        gym.spaces.Box(-10, 10, (3,), np.float32), space, world_model=model, planner="icem",
        horizon=5, planner_kwargs=BUDGET["icem"], seed=0, objective=obj,
        goal_obs=np.zeros(3, np.float32), cost_Q=[1.0, 1.0, 0.1],
    )  # fmt: skip
    got = []
    for start in (True, False, False):
        a, _ = policy.predict(z.numpy(), episode_start=np.array([start, start]), deterministic=True)
        got.append(a[:, 0])
    np.testing.assert_allclose(np.stack(got), EXPECTED_POLICY[("policy", obj)], rtol=0, atol=1e-6)


# -- the seam itself ------------------------------------------------------------------------------
def test_the_controller_is_what_plan_wraps():
    from ccmbrl.planning import MPCController

    model, space, z = mlp_world()
    for obj in ("return", "quadratic"):
        cost = objective("mlp", obj, model, z)
        old = make_planner("icem", horizon=5, seed=0, **BUDGET["icem"])
        ctrl = MPCController(model, make_planner("icem", horizon=5, seed=0, **BUDGET["icem"]),
                             space, objective=cost)  # fmt: skip
        for _ in range(2):  # the warm start lives in the optimiser either way
            np.testing.assert_array_equal(ctrl.plan(z), old.plan(model, z, cost, space))


def test_model_env_rollout_evaluate_and_codec():
    from ccmbrl.planning import LatentModelEnv, ModelActionSpace

    model, space, z = mlp_world()
    env = LatentModelEnv(model, space, RewardObjective(model))
    a = torch.rand(2, 4, 3, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.no_grad():
        zs = env.rollout(z, a)
        manual = z[:, None].expand(2, 4, 3)
        for k in range(3):
            manual = model.transition(manual, a[:, :, k])
            torch.testing.assert_close(zs[:, :, k], manual)
        torch.testing.assert_close(env.evaluate(z, a), RewardObjective(model)(zs, a, start=z))
        torch.testing.assert_close(env.at(z)(a), env.evaluate(z, a))
    assert env.actions == ModelActionSpace(1)
    np.testing.assert_allclose(env.from_model(env.to_model(np.array([[1.5]]))), [[1.5]])
    cart = LatentModelEnv(StateOracle("CartPole-v1"), gym.spaces.Discrete(2))
    assert cart.actions == ModelActionSpace(2, discrete=True)
    assert cart.from_model(cart.to_model(np.array([1, 0]))).tolist() == [1, 0]
    with pytest.raises(TypeError, match="not supported"):
        ModelActionSpace.of(gym.spaces.MultiDiscrete([2, 2]))
    with pytest.raises(ValueError, match="unbounded"):
        ModelActionSpace.of(gym.spaces.Box(-np.inf, np.inf, (1,)))
    with pytest.raises(ValueError, match="action_dim=1"):
        LatentModelEnv(model, gym.spaces.Box(-1, 1, (2,)))
    with pytest.raises(TypeError, match="no objective"):
        LatentModelEnv(model, space).evaluate(z, a)


@pytest.mark.parametrize("name", ["random", "cem", "icem", "mppi"])
def test_samplers_optimise_a_cost_function_without_a_model(name):
    from ccmbrl.planning import ModelActionSpace

    target = torch.tensor([0.5, -0.25])

    def cost_fn(a):  # (B, S, H, m) -> (B, S): no model anywhere
        return ((a - target) ** 2).sum((-1, -2))

    planner = make_planner(name, horizon=3, seed=0, num_samples=400)
    seq = planner.optimize(cost_fn, ModelActionSpace(2), rows=2)
    assert seq.shape == (2, 3, 2) and planner.solution is seq
    assert float(cost_fn(seq[:, None]).max()) < 0.5  # the cold start (zeros) costs 0.94
    # the box is the optimiser's only constraint
    far = planner.optimize(lambda a: -a.sum((-1, -2)), ModelActionSpace(2, low=-0.5, high=0.5))
    assert float(far.max()) <= 0.5


def test_ilqr_gets_the_model_only_through_local_dynamics():
    from ccmbrl.planning import ILQR, LatentModelEnv, LocalDynamics, ModelActionSpace

    model, space, z = balance()
    env = LatentModelEnv(model, space, objective("balance", "quadratic", model, z))
    with pytest.raises(TypeError, match=r"dynamics=model_env\.at\(z0\)"):
        ILQR(horizon=3).optimize(env.at(z), env.actions, rows=2)
    with pytest.raises(TypeError, match="Discrete"):
        ILQR(horizon=3).optimize(env.at(z), ModelActionSpace(2, discrete=True), dynamics=env.at(z))
    assert isinstance(env.at(z), LocalDynamics)
    seq = ILQR(3, horizon=5).optimize(env.at(z), env.actions, rows=2, dynamics=env.at(z))
    np.testing.assert_allclose(
        env.from_model(seq[:, 0])[:, 0], EXPECTED[("balance", "quadratic", "ilqr")][0], atol=1e-6
    )


def test_controller_resolves_the_objective_once_and_plans_a_batch():
    from ccmbrl.planning import MPCController, RewardObjective

    model, space, z = mlp_world()
    ctrl = MPCController(model, make_planner("random", horizon=3, seed=0), space)
    assert ctrl.objective_name == "return" and isinstance(ctrl.objective, RewardObjective)
    assert ctrl.objective is ctrl.objective  # built once
    assert ctrl.plan(torch.cat([z, z, z])).shape == (6, 1)  # every row in one call
    no_head = MLP((3,), 1, hidden=8, layers=1, reward=False)
    quad = MPCController(no_head, make_planner("random", horizon=3), space)
    assert quad.objective_name == "quadratic"
    with pytest.raises(ValueError, match="needs a goal latent"):
        quad.plan(z)
    goal = torch.zeros(3)
    quad.set_goal_latent(lambda: goal)
    assert quad.objective is quad.objective and torch.equal(quad.objective.goal, goal)
    with pytest.raises(ValueError, match="needs a reward head"):
        MPCController(no_head, make_planner("random"), space, objective="return")
    with pytest.raises(ValueError, match="objective='best' is unknown"):
        MPCController(model, make_planner("random"), space, objective="best")
    with pytest.raises(TypeError, match="make_planner"):
        MPCController(model, "icem", space)


def test_mpc_policy_and_latent_mpc_are_thin_users_of_the_controller():
    from ccmbrl.agents import MPCPolicy
    from ccmbrl.evaluation import LatentMPC

    model, space, z = mlp_world()
    policy = MPCPolicy(gym.spaces.Box(-10, 10, (3,), np.float32), space, world_model=model,
                       planner="random", horizon=4, seed=0)  # fmt: skip
    assert policy.planner is policy.controller.optimizer and policy.objective_name == "return"
    lmpc = LatentMPC(model, make_planner("random", horizon=4, seed=0), "auto", space,
                     latent_fn=lambda obs, info: torch.as_tensor(obs)[None])  # fmt: skip
    np.testing.assert_array_equal(
        lmpc.act(z[1].numpy(), {}), policy.predict(z[1].numpy(), episode_start=[True])[0]
    )


def test_one_horizon_resolver():
    from ccmbrl import evaluation as ev
    from ccmbrl.planning import DEFAULT_HORIZON, resolve_horizon
    from ccmbrl.tasks import get_task

    pendulum = gym.make("Pendulum-v1")
    assert resolve_horizon(pendulum) == 40  # 2 s at Gymnasium's dt = 0.05
    pendulum.unwrapped.dt = 0.1
    assert resolve_horizon(pendulum) == 20  # the env's own dt is read
    assert (
        resolve_horizon("Pendulum-v1", dt=0.1)
        == 20
        == resolve_horizon(get_task("Pendulum-v1"), dt=0.1)
    )
    assert resolve_horizon(gym.make("CartPole-v1")) == 50
    assert resolve_horizon(pendulum, 7) == 7  # an explicit horizon wins
    assert resolve_horizon("NoTask-v0") == resolve_horizon(None) == DEFAULT_HORIZON
    # the evaluator's protocols pass their horizon as the explicit override: values unchanged
    for name, horizon in (("pendulum-swingup", 10), ("cartpole", 5)):
        protocol = ev.get_protocol(name)
        env = gym.make(
            "ccmbrl/PixelCartPole-v1" if name == "cartpole" else "ccmbrl/PixelPendulum-v1"
        )
        assert ev.oracle_controller(env, protocol, "random").planner.horizon == horizon
        env.close()
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="horizon="):
            resolve_horizon(pendulum, bad)
    with pytest.raises(TypeError, match="env_or_task"):
        resolve_horizon(3.0)
