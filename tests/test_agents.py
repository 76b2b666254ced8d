"""MPCAgent / MPCPolicy: SB3 protocol, save/load, determinism, SB3 tools, and bad input.

Budgets are tiny (tens of env steps, 1 epoch, a few dozen planner samples): these tests check the
plumbing, not control quality (that is benchmarks/bench_planning.py's job).
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent, MPCPolicy
from ccmbrl.envs import reset_to_state
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C, MODELS

PENDULUM = "ccmbrl/PixelPendulum-v1"
CARTPOLE = "ccmbrl/PixelCartPole-v1"
EPISODE = 24  # short episodes so that a few dozen steps finish some (Monitor info, logs)

SMALL_PLANNERS = {
    "random": dict(num_samples=16),
    "cem": dict(num_samples=16, num_elites=4, iterations=2),
    "icem": dict(num_samples=16, num_elites=4, iterations=2),
    "mppi": dict(num_samples=16),
    "ilqr": dict(iterations=1),
}


def _env(env_id: str = PENDULUM, **kwargs) -> gym.Env:
    return gym.make(env_id, max_episode_steps=EPISODE, **kwargs)


def _agent(env=None, policy="E2C", planner="cem", **kwargs) -> MPCAgent:
    defaults = dict(
        planner=planner,
        horizon=3,
        planner_kwargs=SMALL_PLANNERS[planner],
        learning_starts=16,
        train_freq=16,
        n_epochs=1,
        batch_size=16,
        seed=0,
        device="cpu",
    )
    defaults.update(kwargs)
    return MPCAgent(policy, _env() if env is None else env, **defaults)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> MPCAgent:
    """One agent trained for two short episodes, shared by the read-only tests."""
    agent = _agent(tensorboard_log=str(tmp_path_factory.mktemp("tb")))
    return agent.learn(2 * EPISODE)


def _scalars(run_dir: str) -> set[str]:
    acc = EventAccumulator(run_dir)
    acc.Reload()
    return set(acc.Tags()["scalars"])


# -- learning follows SB3's protocol -------------------------------------------------------------
def test_learn_protocol_and_logs(trained: MPCAgent) -> None:
    assert trained.num_timesteps == 2 * EPISODE
    assert len(trained.replay_buffer) == 2 * EPISODE
    # refits at 16, 32 (and 48 is the end): every train_freq steps after learning_starts
    assert trained._n_updates == 2
    assert len(trained.ep_info_buffer) == 2
    assert all(ep["l"] == EPISODE for ep in trained.ep_info_buffer)
    run_dir = trained.logger.get_dir()
    assert os.path.basename(run_dir) == "MPC_1"
    tags = _scalars(run_dir)
    for key in (
        "rollout/ep_rew_mean",
        "rollout/ep_len_mean",
        "time/fps",
        "train/loss",
        "train/learning_rate",
        "controllability/log_det_W",
        "controllability/log_min_eig_W",
    ):
        assert key in tags, f"{key} missing from {sorted(tags)}"


def test_buffer_dataset_views_memmap(trained: MPCAgent) -> None:
    ds = trained.buffer_dataset()
    assert len(ds) == 2 * EPISODE
    assert ds.obs.dtype == torch.uint8 and tuple(ds.obs.shape[1:]) == (2, 48, 48)
    assert ds.action.shape == (2 * EPISODE, 1) and ds.action.dtype == torch.float32
    storage = trained.replay_buffer.storage._storage
    assert ds.obs.data_ptr() == storage["obs"].data_ptr()  # no copy
    # consecutive transitions chain: next_obs of step t is obs of step t+1 (within an episode)
    assert torch.equal(ds.next_obs[0], ds.obs[1])
    assert bool(ds.terminated.any()) is False  # pendulum only truncates


def test_goal_latent_and_default_horizon(trained: MPCAgent) -> None:
    env = _env()
    goal_obs, _ = reset_to_state(env, np.zeros(2))
    np.testing.assert_array_equal(trained.goal_obs, goal_obs)
    with torch.no_grad():
        expected = trained.world_model.encode(torch.as_tensor(goal_obs)[None]).mean[0]
    torch.testing.assert_close(trained.policy.goal_latent, expected)
    torch.testing.assert_close(trained.policy.cost.goal.reshape(-1), expected)
    # horizon=None: the task's default for Pendulum-v1 at dt=0.05 looks 2 s ahead
    agent = _agent(horizon=None)
    assert agent.horizon == 40 and agent.policy.planner.horizon == 40


@pytest.mark.parametrize("planner", sorted(SMALL_PLANNERS))
def test_every_planner_acts_in_the_action_space(planner: str) -> None:
    agent = _agent(planner=planner, learning_starts=8, train_freq=100)
    agent.learn(12)
    assert agent._n_updates == 1
    obs, _ = _env().reset(seed=3)
    action, state = agent.predict(obs, deterministic=True)
    assert state is None
    assert action.shape == (1,) and agent.action_space.contains(action.astype(np.float32))


@pytest.mark.parametrize("model", sorted(set(MODELS) - {"MLP"}))  # MLP: state envs, below
def test_every_pixel_world_model(model: str) -> None:
    agent = _agent(policy=model, learning_starts=8, train_freq=100)
    assert type(agent.world_model) is MODELS[model]
    agent.learn(12)
    obs, _ = _env().reset(seed=0)
    action, _ = agent.predict(obs, deterministic=True)
    assert np.isfinite(action).all() and abs(float(action[0])) <= 2.0


def test_discrete_cartpole_with_cem() -> None:
    agent = _agent(env=_env(CARTPOLE), learning_starts=8, train_freq=100)
    agent.learn(12)
    obs, _ = _env(CARTPOLE).reset(seed=0)
    action, _ = agent.predict(obs, deterministic=True)
    assert action.shape == () and int(action) in (0, 1)
    assert agent.horizon == 3


# -- policy / world model forms -----------------------------------------------------------------
def test_policy_as_class_and_instance() -> None:
    env = _env()
    model = E2C.for_env(env, latent_dim=3)
    agent = _agent(env=env, policy=model)
    assert agent.world_model is model and isinstance(agent.policy, MPCPolicy)
    agent = _agent(policy=E2C, policy_kwargs=dict(latent_dim=3))
    assert agent.world_model.latent_dim == 3
    assert "world_model.frames.encoder" in "".join(agent.policy.state_dict())


def test_beta_shorthand_and_plugins() -> None:
    agent = _agent(beta=0.5)
    (plugin,) = [p for p in agent.plugins if isinstance(p, ControllabilityLoss)]
    assert plugin.beta == 0.5
    assert _agent().plugins[0].beta == 0.0  # beta = 0 still measures controllability
    with pytest.raises(ValueError, match="pass one of them"):
        _agent(beta=0.5, plugins=[ControllabilityLoss(beta=1.0)])
    with pytest.raises(ValueError, match="beta"):
        _agent(beta=-1.0)


def test_dataset_seeds_the_buffer() -> None:
    from ccmbrl.data import collect

    ds = collect(PENDULUM, 32, seed=0)
    agent = _agent(dataset=ds, learning_starts=0, train_freq=1000)
    assert len(agent.replay_buffer) == 32
    buffered = agent.buffer_dataset()
    assert torch.equal(buffered.obs, ds.obs) and torch.equal(buffered.action, ds.action)
    agent.learn(4)  # fits on the offline data right away, then acts by MPC
    assert agent._n_updates == 1 and len(agent.replay_buffer) == 36


# -- predict, determinism, save/load --------------------------------------------------------------
def test_predict_single_and_batched(trained: MPCAgent) -> None:
    vec = make_vec_env(PENDULUM, n_envs=3, seed=0)
    obs = vec.reset()
    actions, _ = trained.predict(obs, episode_start=np.ones(3, bool), deterministic=True)
    assert actions.shape == (3, 1)
    one, _ = trained.predict(obs[1], episode_start=np.array([True]), deterministic=True)
    assert one.shape == (1,)
    again, _ = trained.predict(obs, episode_start=np.ones(3, bool), deterministic=True)
    np.testing.assert_array_equal(again, actions)  # a full reset reseeds: same batch, same actions
    # partial episode starts reset only those rows
    trained.predict(obs, episode_start=np.array([False, True, False]), deterministic=True)
    vec.close()


def test_deterministic_episode_start_is_pure_and_survives_save_load(trained, tmp_path) -> None:
    obs, _ = _env().reset(seed=7)
    start = np.array([True])
    a1, _ = trained.predict(obs, episode_start=start, deterministic=True)
    trained.predict(obs, deterministic=False)  # advance the planner's generator and warm start
    a2, _ = trained.predict(obs, episode_start=start, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    path = tmp_path / "mpc.zip"
    trained.save(path)
    loaded = MPCAgent.load(path, env=_env())
    a3, _ = loaded.predict(obs, episode_start=start, deterministic=True)
    np.testing.assert_array_equal(a1, a3)
    assert loaded.horizon == trained.horizon and loaded.planner == trained.planner
    for (k, v), (k2, v2) in zip(
        trained.policy.state_dict().items(), loaded.policy.state_dict().items()
    ):
        assert k == k2 and torch.equal(v, v2)
    # the replay buffer is not saved; the loaded agent starts an empty one and can keep learning
    assert len(loaded.replay_buffer) == 0
    loaded.learn(EPISODE, reset_num_timesteps=False)
    assert loaded.num_timesteps == 3 * EPISODE
    # predicting without an env works too
    alone = MPCAgent.load(path)
    assert alone.get_env() is None
    np.testing.assert_array_equal(
        alone.predict(obs, episode_start=start, deterministic=True)[0], a1
    )


def test_set_env_and_get_env(trained: MPCAgent) -> None:
    agent = _agent()
    new_env = _env()
    agent.set_env(new_env)
    assert agent.get_env().envs[0].unwrapped is new_env.unwrapped
    with pytest.raises(ValueError, match="spaces"):
        agent.set_env(_env(CARTPOLE))


# -- SB3 tools -----------------------------------------------------------------------------------
def test_sb3_tools_evaluate_eval_checkpoint_vec(tmp_path) -> None:
    vec = make_vec_env(PENDULUM, n_envs=2, seed=0, env_kwargs=dict(max_episode_steps=EPISODE))
    agent = _agent(env=vec, learning_starts=16, train_freq=16)
    eval_cb = EvalCallback(
        make_vec_env(PENDULUM, n_envs=1, env_kwargs=dict(max_episode_steps=EPISODE)),
        eval_freq=20,
        n_eval_episodes=1,
        log_path=str(tmp_path / "eval"),
        verbose=0,
    )
    ckpt_cb = CheckpointCallback(
        save_freq=10, save_path=str(tmp_path / "ckpt"), name_prefix="mpc", save_replay_buffer=True
    )
    agent.learn(2 * EPISODE, callback=[eval_cb, ckpt_cb], progress_bar=True)
    assert agent.num_timesteps == 2 * EPISODE  # two envs: 24 VecEnv steps
    assert len(agent.replay_buffer) == 2 * EPISODE
    assert eval_cb.n_calls == EPISODE and np.isfinite(eval_cb.last_mean_reward)
    assert os.path.exists(tmp_path / "eval" / "evaluations.npz")
    saved = sorted(os.listdir(tmp_path / "ckpt"))
    assert saved == [  # every 10 calls of two envs: at 20 and 40 steps
        "mpc_20_steps.zip",
        "mpc_40_steps.zip",
        "mpc_replay_buffer_20_steps.pkl",
        "mpc_replay_buffer_40_steps.pkl",
    ]
    loaded = MPCAgent.load(tmp_path / "ckpt" / "mpc_40_steps.zip", env=_env())
    assert loaded.num_timesteps == 40
    # the buffer "pkl" is a dataset folder (no pickle), holding the 40 steps taken so far
    loaded.load_replay_buffer(tmp_path / "ckpt" / "mpc_replay_buffer_40_steps.pkl")
    assert len(loaded.replay_buffer) == 40
    assert torch.equal(loaded.buffer_dataset().obs, agent.buffer_dataset().obs[:40])
    mean, std = evaluate_policy(agent, Monitor(_env()), n_eval_episodes=1, deterministic=True)
    assert np.isfinite(mean) and std >= 0.0


# -- bad input -----------------------------------------------------------------------------------
def test_unknown_planner_and_policy_names() -> None:
    with pytest.raises(ValueError, match="unknown planner 'nope'"):
        MPCAgent("E2C", _env(), planner="nope", horizon=3)
    with pytest.raises(ValueError, match="policy='MlpPolicy' is not a known world model"):
        MPCAgent("MlpPolicy", _env(), horizon=3)
    with pytest.raises(TypeError, match="policy=42"):
        MPCAgent(42, _env(), horizon=3)


def test_bad_observations(trained: MPCAgent) -> None:
    obs, _ = _env().reset(seed=0)
    with pytest.raises(ValueError, match="observation shape"):
        trained.predict(obs[:, :40])
    with pytest.raises(TypeError, match="dtype float32"):
        trained.predict(obs.astype(np.float32) / 255.0)
    bad = obs.astype(np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        trained.predict(bad)
    env_reset = _env().reset(seed=0)
    with pytest.raises(ValueError, match="tuple"):
        trained.predict(env_reset)


def test_action_space_the_planner_cannot_handle() -> None:
    with pytest.raises(TypeError, match="ILQR cannot plan over the Discrete"):
        _agent(env=_env(CARTPOLE), planner="ilqr")
    multi = gym.wrappers.TransformAction(
        _env(CARTPOLE), lambda a: int(a[0]), gym.spaces.MultiDiscrete([2, 2])
    )
    with pytest.raises(TypeError, match="MultiDiscrete"):
        _agent(env=multi)


def test_load_onto_mismatched_env(trained: MPCAgent, tmp_path) -> None:
    path = tmp_path / "mpc.zip"
    trained.save(path)
    with pytest.raises(ValueError, match="cannot load .* onto this env: Observation spaces"):
        MPCAgent.load(path, env=_env(CARTPOLE))
    other_size = gym.make("ccmbrl/PixelPendulum-v1", max_episode_steps=EPISODE)
    other_size = gym.wrappers.TransformAction(
        other_size, lambda a: a, gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    )
    with pytest.raises(ValueError, match="Action spaces do not match"):
        MPCAgent.load(path, env=other_size)


# -- state observations: the "MLP" model plans on the predicted return -----------------------------
@pytest.mark.parametrize("env_id", ["Pendulum-v1", "CartPole-v1", "MountainCarContinuous-v0"])
def test_mlp_agent_on_state_envs(env_id: str) -> None:
    env = gym.make(env_id, max_episode_steps=EPISODE)
    agent = MPCAgent(
        "auto",
        env,
        horizon=4,
        planner_kwargs=dict(num_samples=16, num_elites=4, iterations=2),
        learning_starts=16,
        train_freq=16,
        n_epochs=1,
        batch_size=16,
        policy_kwargs=dict(hidden=16),
        seed=0,
        device="cpu",
    )
    assert type(agent.world_model).__name__ == "MLP"
    assert agent.policy.objective_name == "return"
    agent.learn(40)
    assert agent._n_updates >= 1
    obs, _ = env.reset(seed=1)
    action, _ = agent.predict(obs, deterministic=True)
    assert env.action_space.contains(
        np.asarray(action, dtype=env.action_space.dtype).reshape(env.action_space.shape)
        if env.action_space.shape
        else int(action)
    )
    # termination (a head, or the task's known flag) follows the task's facts
    model = agent.world_model
    z = torch.as_tensor(obs, dtype=torch.float32)[None]
    a = torch.zeros(1, model.action_dim)
    assert (model.continuation(z, a, z) is not None) == (env_id != "Pendulum-v1")
    assert (model.known_reward is not None) == (
        env_id in ("CartPole-v1", "MountainCarContinuous-v0")
    )


def test_quadratic_objective_needs_a_pixel_env() -> None:
    with pytest.raises(ValueError, match="objective='return'"):
        MPCAgent("MLP", "Pendulum-v1", objective="quadratic", seed=0, device="cpu")
    with pytest.raises(ValueError, match="objective"):
        MPCAgent("MLP", "Pendulum-v1", objective="bogus", seed=0, device="cpu")


def test_predict_refuses_torch_tensors_and_empty_batches() -> None:
    agent = _agent()
    obs, _ = _env().reset(seed=0)
    with pytest.raises(TypeError, match="numpy"):
        agent.predict(torch.as_tensor(obs))
    with pytest.raises(ValueError, match="empty"):
        agent.predict(np.zeros((0, *obs.shape), dtype=obs.dtype))


def test_bad_cost_weights_are_reported_as_such() -> None:
    with pytest.raises(ValueError, match="Q="):
        _agent(cost_Q=[1.0, float("nan")])
    with pytest.raises(ValueError, match="R="):
        _agent(cost_R=-1.0)


# -- issue 21: argument types, tiny buffers, what save refuses ------------------------------------
def test_real_number_types_and_learn_arguments(tmp_path) -> None:
    agent = _agent(beta=np.float32(0.5), tensorboard_log=tmp_path / "tb")  # a Path is fine too
    assert agent.beta == 0.5 and agent.plugins[0].beta == 0.5
    assert agent.tensorboard_log == str(tmp_path / "tb")
    with pytest.raises(TypeError, match="beta=True must be a float >= 0"):
        _agent(beta=True)
    with pytest.raises(ValueError, match="total_timesteps=-5 must be a whole number"):
        agent.learn(-5)
    with pytest.raises(ValueError, match="total_timesteps=2.5"):
        agent.learn(2.5)
    with pytest.raises(ValueError, match="tensorboard_log=5 must be a folder path"):
        _agent(tensorboard_log=5)
    with pytest.raises(ValueError, match="learning_rate='fast' must be a finite number > 0"):
        _agent(learning_rate="fast")


def test_learning_starts_zero_waits_for_two_transitions() -> None:
    agent = MPCAgent(
        "MLP", gym.make("Pendulum-v1"), learning_starts=0, horizon=2, seed=0, device="cpu",
        planner_kwargs=dict(num_samples=8, num_elites=2), policy_kwargs=dict(hidden=16),
    )  # fmt: skip
    agent.learn(3)  # a fit on one transition has no spread to normalise by: it waits for two
    assert agent.num_timesteps == 3 and agent._n_updates == 1 and agent._last_fit_timestep == 2
    assert all(torch.isfinite(p).all() for p in agent.world_model.parameters())


class _MyPlugin:
    """A user's loss plugin: code, so it has no JSON form."""

    def __call__(self, model, batch, z):
        return torch.zeros(()), {}


def test_save_refuses_what_has_no_json_form_and_load_takes_it_back(tmp_path) -> None:
    agent = _agent(plugins=[_MyPlugin()])
    path = tmp_path / "mpc.zip"
    with pytest.raises(ValueError, match=r"attribute plugins=.*exclude=\['plugins'\]"):
        agent.save(path)
    assert not path.exists()
    agent.save(path, exclude=["plugins"])
    loaded = MPCAgent.load(path, env=_env(), plugins=[_MyPlugin()])
    assert [type(p) for p in loaded.plugins] == [_MyPlugin]
    with pytest.raises(ValueError, match="learning_rate=.*schedule"):
        _agent(learning_rate=lambda progress: 1e-3 * progress).save(path)
    with pytest.raises(ValueError, match=r"\['no_such_name'\].*not MPCAgent arguments"):
        MPCAgent.load(path, no_such_name=1)
