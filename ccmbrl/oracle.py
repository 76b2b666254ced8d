"""StateOracle: a world model whose latent is the true state and whose transition the true physics.

It is the physical limit for control quality: a planner driving a :class:`StateOracle` shows what
that planner can do with perfect dynamics, so a learned model can be judged against it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.envs import ENV_RECORDS, EnvRecord, base_env_id
from ccmbrl.models.base import WorldModel
from ccmbrl.tasks import get_task


def _oracle_record(env: Any) -> EnvRecord:
    """The record of the env (an id, pixel ids included, or an env) whose exact dynamics the
    oracle has: its ``oracle_family``, ``physics`` and ``default_dt``."""
    if not isinstance(env, (str, gym.Env)):
        raise TypeError(f"base_id={env!r} is not a string: pass e.g. 'Pendulum-v1'")
    base = base_env_id(env)
    record = ENV_RECORDS.get(base)
    if record is None or record.oracle_family is None or record.physics is None:
        known = sorted(k for k, r in ENV_RECORDS.items() if r.oracle_family is not None)
        raise ValueError(
            f"{base!r} has no exact dynamics in StateOracle, which knows {known}: plan on a "
            "learned model for this env"
        )
    return record


class StateOracle(WorldModel):
    """A :class:`~ccmbrl.models.base.WorldModel` for Pendulum and CartPole with exact dynamics.

    Latents are the true state: Pendulum ``(cos θ, sin θ, θ̇)`` (the angle as cos/sin so that it
    wraps), CartPole ``(x, ẋ, θ, θ̇)`` (the pole never leaves ±12°, so θ stays raw).
    :meth:`transition` is Gymnasium's step written in torch (same equations, clipping and
    integrator), on model-space actions: Pendulum ``a ∈ [-1, 1]`` → torque ``u = max_torque · a``;
    CartPole a one-hot ``(left, right)`` → force ``force_mag · (right − left)``.
    :meth:`linearize` is the base class's autograd Jacobian of :meth:`transition` (iLQR runs on it).

    The oracle cannot see pixels: :meth:`encode` takes true states ``(..., d)`` (e.g.
    ``info["state"]`` or ``env.unwrapped.state``), and raises a clear error on images.

    :param base_id: Gymnasium id of the base env, ``"Pendulum-v1"`` or ``"CartPole-v1"``, or a
        pixel id of one (its base id is asked of ``ccmbrl.envs.base_env_id``); ignored when
        ``env`` is given. The env's record (``ccmbrl.envs.EnvRecord``) says which dynamics it
        has (``oracle_family``) and their constants (``physics``, ``default_dt``)
    :param dt: integration step in seconds (Pendulum ``dt``, CartPole ``tau``); default the env's
    :param env: an env (any wrappers, pixel env included); its unwrapped physics constants
        (dt, masses, limits, integrator) are copied, so the oracle matches that env exactly
    :param obs_shape: observation shape of the pixel env this oracle stands in for
        (only recorded, never read); default the record's pixel view ``(frames, *image_size)``:
        ``(2, 48, 48)`` Pendulum, ``(2, 80, 80)`` CartPole
    """

    #: no pixels: its "latent" is the true state (render states with ``ccmbrl.envs.render_states``)
    has_decoder = False

    def __init__(
        self,
        base_id: str = "Pendulum-v1",
        *,
        dt: float | None = None,
        env: gym.Env | None = None,
        obs_shape: tuple[int, ...] | None = None,
    ) -> None:
        record = _oracle_record(base_id if env is None else env)
        family = record.oracle_family
        if env is not None:  # the env's own constants, which may differ from Gymnasium's
            base = env.unwrapped
            params = {"dt": record.env_dt(env)}
            params.update({k: _number(getattr(base, k)) for k in record.physics})
        else:
            params = {"dt": record.default_dt, **record.physics}
        if dt is not None:
            if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
                raise ValueError(f"dt={dt!r} must be a positive number of seconds, e.g. 0.05")
            params["dt"] = float(dt)
        shape = (
            tuple(obs_shape)
            if obs_shape is not None
            else (record.frames, *record.image_size)  # the record's pixel view
        )
        latent_dim, action_dim = (3, 1) if family == "Pendulum" else (4, 2)
        super().__init__(shape, action_dim, latent_dim)
        self.family = family
        self.base_id = record.base_id
        self.params = params
        self.dt = params["dt"]
        self.state_dim = 2 if family == "Pendulum" else 4

    @property
    def action_space(self) -> gym.Space:
        """The base env's action space (Pendulum ``Box(-max_torque, max_torque, (1,))``, CartPole
        ``Discrete(2)``)."""
        if self.family == "Pendulum":
            t = float(self.params["max_torque"])
            return gym.spaces.Box(-t, t, (1,), np.float32)
        return gym.spaces.Discrete(2)

    # -- states <-> latents ---------------------------------------------------------------------
    def state_to_latent(self, state: Any) -> torch.Tensor:
        """True states ``(..., d)`` → latents ``(..., n)``.

        :param state: Pendulum ``(θ, θ̇)`` or CartPole ``(x, ẋ, θ, θ̇)``, numpy or torch
        :return: float tensor (float32, or the dtype of a floating tensor input)
        """
        if torch.is_tensor(state) and torch.is_floating_point(state):
            s = state
        else:
            s = torch.as_tensor(np.asarray(state), dtype=torch.float32)
        if s.dim() == 0 or s.shape[-1] != self.state_dim:
            raise ValueError(
                f"state of shape {tuple(s.shape)} is not a {self.family} state: pass shape "
                f"(..., {self.state_dim}), e.g. info['state'] or env.unwrapped.state"
            )
        if not torch.isfinite(s).all():
            raise ValueError("state contains NaN or inf: pass a finite true state")
        if self.family == "Pendulum":
            th, thdot = s[..., 0], s[..., 1]
            return torch.stack([torch.cos(th), torch.sin(th), thdot], dim=-1)
        return s.clone()

    def latent_to_state(self, z: torch.Tensor) -> torch.Tensor:
        """Latents ``(..., n)`` → true states ``(..., d)`` (Pendulum θ = atan2(sin, cos) ∈ (−π, π]).

        :param z: latents
        :return: states
        """
        z = torch.as_tensor(z)
        if self.family == "Pendulum":
            return torch.stack([torch.atan2(z[..., 1], z[..., 0]), z[..., 2]], dim=-1)
        return z.clone()

    def state_dataset(self, dataset: Any) -> Any:
        """The same transitions with the oracle's latent (the base env's own state observation:
        Pendulum ``(cos θ, sin θ, θ̇)``, CartPole ``(x, ẋ, θ, θ̇)``) instead of the frames, to
        train a state model (``MLP``) on exactly the data a pixel model sees.

        :param dataset: a ``TransitionDataset`` with ``state`` and ``next_state``
        :return: a ``TransitionDataset`` of float32 state observations
        """
        from ccmbrl.data import TransitionDataset

        if getattr(dataset, "state", None) is None or getattr(dataset, "next_state", None) is None:
            raise ValueError("the dataset has no true states: collect it with ccmbrl.data.collect")
        n = self.latent_dim
        return TransitionDataset.from_tensors(
            obs=self.state_to_latent(torch.as_tensor(dataset.state)).float(),
            next_obs=self.state_to_latent(torch.as_tensor(dataset.next_state)).float(),
            action=dataset.action,
            reward=dataset.reward,
            terminated=dataset.terminated,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (n,), np.float32),
            action_space=dataset.action_space,
            meta={**dict(getattr(dataset, "meta", None) or {}), "observation": "state"},
        )

    # -- the WorldModel interface ---------------------------------------------------------------
    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """A (near-)point-mass posterior at the latent of true states ``(..., d)``.

        :param obs: true states ``(..., d)``; images are refused, since the oracle sees no pixels
        :return: Normal with mean :meth:`state_to_latent` and a tiny scale
        """
        x = torch.as_tensor(obs)
        if x.dim() >= 3 and tuple(x.shape[-3:]) == self.obs_shape:
            raise ValueError(
                f"StateOracle cannot encode images of shape {tuple(x.shape)}: it has no encoder. "
                "Pass the true state instead, e.g. oracle.state_to_latent(info['state']) or "
                "oracle.encode(env.unwrapped.state)"
            )
        loc = self.state_to_latent(obs)
        return torch.distributions.Normal(loc, torch.full_like(loc, 1e-6))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Not available: the oracle has no pixels (render with ``ccmbrl.envs.render_states``).

        :param z: latents
        :raises TypeError: always
        """
        raise TypeError(
            "StateOracle has no decoder: turn latents into states with oracle.latent_to_state(z) "
            "and render them with ccmbrl.envs.render_states(base_id, states, size)"
        )

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """Not available: the oracle is exact and has nothing to fit.

        :param batch: a training batch
        :raises TypeError: always
        """
        raise TypeError("StateOracle is exact and has no parameters: there is nothing to fit")

    #: The oracle knows the env's own reward (and termination), so it plans on the true return.
    has_reward = True

    def reward(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Gymnasium's reward of the step (Pendulum: ``−(θ² + 0.1 θ̇² + 0.001 u²)`` of the state
        before the step; CartPole: 1 per step).

        :param z: latents before the step ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :param z_next: latents after the step
        :return: rewards ``(...)``
        """
        if self.family == "Pendulum":
            th = torch.atan2(z[..., 1], z[..., 0])
            u = a[..., 0].to(z.dtype) * self.params["max_torque"]
            return -(th**2 + 0.1 * z[..., 2] ** 2 + 0.001 * u**2)
        return torch.ones_like(z[..., 0])

    def continuation(
        self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor
    ) -> torch.Tensor | None:
        """CartPole: 1 while the next state is inside its record's limits (Gymnasium's |x| ≤ 2.4,
        |θ| ≤ 12°), else 0. Pendulum: ``None`` (it never terminates).

        :param z: latents before the step
        :param a: model-space actions
        :param z_next: latents after the step
        :return: continuation flags ``(...)`` or ``None``
        """
        if self.family == "Pendulum":
            return None
        return ENV_RECORDS[self.base_id].within_limits(z_next).to(z_next.dtype)

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Gymnasium's step in torch on latents ``(..., n)`` and model actions ``(..., m)``.

        :param z: latents
        :param a: model-space actions (Pendulum ``[-1, 1]``, CartPole one-hot)
        :return: next latents ``(..., n)``, in the dtype of ``z``
        """
        a = a.to(z.dtype)
        p = self.params
        dt = p["dt"]
        if self.family == "Pendulum":
            th = torch.atan2(z[..., 1], z[..., 0])
            thdot = z[..., 2]
            # Model space [-1, 1] -> torque, then Gymnasium's clip (a no-op inside the Box).
            u = (a[..., 0] * p["max_torque"]).clamp(-p["max_torque"], p["max_torque"])
            acc = 3.0 * p["g"] / (2.0 * p["l"]) * torch.sin(th) + 3.0 / (p["m"] * p["l"] ** 2) * u
            newthdot = (thdot + acc * dt).clamp(-p["max_speed"], p["max_speed"])
            newth = th + newthdot * dt
            return torch.stack([torch.cos(newth), torch.sin(newth), newthdot], dim=-1)
        x, x_dot, theta, theta_dot = z.unbind(-1)
        force = p["force_mag"] * (a[..., 1] - a[..., 0])
        total_mass = p["masspole"] + p["masscart"]
        polemass_length = p["masspole"] * p["length"]
        cos, sin = torch.cos(theta), torch.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sin) / total_mass
        thetaacc = (p["gravity"] * sin - cos * temp) / (
            p["length"] * (4.0 / 3.0 - p["masspole"] * cos**2 / total_mass)
        )
        xacc = temp - polemass_length * thetaacc * cos / total_mass
        if p["kinematics_integrator"] == "euler":
            x, x_dot = x + dt * x_dot, x_dot + dt * xacc
            theta, theta_dot = theta + dt * theta_dot, theta_dot + dt * thetaacc
        else:  # Gymnasium's semi-implicit Euler
            x_dot = x_dot + dt * xacc
            x = x + dt * x_dot
            theta_dot = theta_dot + dt * thetaacc
            theta = theta + dt * theta_dot
        return torch.stack([x, x_dot, theta, theta_dot], dim=-1)

    def config(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments (physics constants other than dt are the defaults
        of ``base_id`` unless the oracle was built from an env)."""
        return {"base_id": self.base_id, "dt": self.dt, "obs_shape": list(self.obs_shape)}


# -- task facts (kept as functions for the planners' API; the facts live in ccmbrl.tasks) ------
def _number(value: Any) -> Any:
    """A physics constant as read from an env: numbers as float, anything else (an integrator's
    name) as it is."""
    if isinstance(value, (int, float, np.number)) and not isinstance(value, bool):
        return float(value)
    return value


def goal_state_for(base_id: str) -> np.ndarray:
    """The regulation goal of a known task as a true state (float64), from :mod:`ccmbrl.tasks`.

    Pendulum ``(θ, θ̇) = (0, 0)``: upright at rest. CartPole ``(x, ẋ, θ, θ̇) = 0``: centred upright.

    :param base_id: Gymnasium id of the base env, e.g. ``"Pendulum-v1"``
    :return: the goal state
    """
    return get_task(base_id).goal()


def default_horizon(base_id: str, dt: float | None = None) -> int:
    """A planning horizon that can solve the task (:meth:`ccmbrl.tasks.Task.default_horizon`).

    Pendulum: ``ceil(2.0 / dt)`` steps (40 at Gymnasium's dt = 0.05, 20 at the paper's dt = 0.1);
    CartPole: ``ceil(1.0 / τ)`` (50 at τ = 0.02). docs/planners.md shows why shorter look-aheads
    fail even with the true dynamics.

    :param base_id: Gymnasium id of the base env
    :param dt: the env's time step in seconds (default: Gymnasium's)
    :return: horizon in steps
    """
    return get_task(base_id).default_horizon(dt)


def swingup_limit(
    oracle: StateOracle, starts: np.ndarray, steps: int, goal_radius: float, max_steps: int = 40
) -> list[float]:
    """The most time-in-goal any controller can reach from each pendulum start: the physical limit.

    The fewest steps ``n`` into ``|θ| ≤ goal_radius`` under ``|u| ≤ max_torque`` are searched over
    every bang-bang torque sequence with up to three switches (time-optimal control of the
    pendulum is bang-bang) on the oracle's own dynamics; then at most ``steps − n + 1`` of the
    states ``s_1 … s_steps`` lie in the goal. (An estimate from a restricted search: measured here
    the best planners on the true dynamics stay just below it.)

    :param oracle: a Pendulum :class:`StateOracle` (its ``dt`` and limits are used)
    :param starts: true start states ``(N, 2)``
    :param steps: episode length
    :param goal_radius: goal half-width in radians
    :param max_steps: longest sequence searched
    :return: the limit per start, in [0, 1]
    """
    if oracle.family != "Pendulum":
        raise ValueError(f"swingup_limit needs a Pendulum oracle, not {oracle.family}")
    T = min(int(steps), int(max_steps))
    seqs = []
    for sign in (-1.0, 1.0):
        seqs.append(np.full(T, sign))
        for cuts in itertools.combinations(range(1, T), 3):
            a, edges = np.empty(T), (0, *cuts, T)
            for j in range(4):
                a[edges[j] : edges[j + 1]] = sign * (-1) ** j
            seqs.append(a)
    u = torch.tensor(np.stack(seqs), dtype=torch.float64)[..., None]  # (S, T, 1), model space
    limits = []
    for start in np.asarray(starts, dtype=np.float64):
        z = oracle.state_to_latent(torch.tensor(start)).expand(len(u), 3)
        first = torch.full((len(u),), T + 1)
        for t in range(T):
            z = oracle.transition(z, u[:, t])
            inside = torch.abs(torch.atan2(z[:, 1], z[:, 0])) <= goal_radius
            first = torch.where(inside & (first > T), torch.full_like(first, t + 1), first)
        limits.append(max(0.0, (int(steps) - int(first.min()) + 1) / int(steps)))
    return limits
