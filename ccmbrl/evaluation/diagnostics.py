"""Diagnostics of a world model: controllability, a linear probe, k-step prediction errors.

All of them measure the model open loop (no controller): ``ln det W`` / ``ln λ_min W`` of its
linearisation on a dataset (:func:`model_controllability`), how linearly its latents encode the
true state (:func:`fit_linear_probe`), and how far its open-loop predictions drift from the env's
own trajectory (:func:`prediction_error`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.control import log_det_gramian, log_min_eig_gramian
from ccmbrl.envs import base_env_id, reset_to_state
from ccmbrl.evaluation.controllers import RandomController, ZeroController
from ccmbrl.evaluation.protocols import state_features
from ccmbrl.models.base import WorldModel, to_model_action
from ccmbrl.planning.model_env import LatentModelEnv

__all__ = [
    "LinearProbe",
    "fit_linear_probe",
    "model_controllability",
    "open_loop_latents",
    "prediction_error",
    "rollout_actions",
    "state_features",
    "true_trajectory",
]


def encode_means(model: WorldModel, obs: torch.Tensor, batch_size: int = 512) -> torch.Tensor:
    """The encoder means of observations, in batches, without gradients.

    :param model: the world model
    :param obs: observations ``(N, ...)``
    :param batch_size: observations encoded at a time (bounds the memory)
    :return: latents ``(N, latent_dim)``
    """
    with torch.no_grad():
        return torch.cat(
            [model.encode(obs[i : i + batch_size]).mean for i in range(0, len(obs), batch_size)]
        )


def model_controllability(
    model: WorldModel, dataset: Any, *, max_samples: int = 2048, seed: int = 0
) -> dict[str, float]:
    """Mean ``ln det W`` and mean ``ln λ_min W`` over the latents of a dataset's observations.

    ``W`` is the Gramian of the model's linearisation at ``(z, a)`` with ``z`` the encoder mean
    of ``obs`` and ``a`` the dataset action; values are exact (computed in float64 from ``C``;
    a floor of 1e-30 keeps an uncontrollable pair finite).

    :param model: the world model
    :param dataset: a ``TransitionDataset`` (``obs``, ``action``, ``action_space``)
    :param max_samples: at most this many (seeded random) transitions are used
    :param seed: seed of the subsample
    :return: ``{"log_det_W": ..., "log_min_eig_W": ...}``
    """
    n = len(dataset)
    if n == 0:
        raise ValueError(
            "the dataset is empty: collect transitions before measuring controllability"
        )
    idx = torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:max_samples]
    obs, act = dataset.obs[idx], dataset.action[idx]
    z = encode_means(model, obs)
    a = to_model_action(dataset.action_space, act).to(z.device)
    A, B = model.linearize(z, a)
    A, B = A.detach().double(), B.detach().double()
    return {
        "log_det_W": float(log_det_gramian(A, B, eps=1e-30).mean()),
        "log_min_eig_W": float(log_min_eig_gramian(A, B, eps=1e-30).mean()),
    }


@dataclass
class LinearProbe:
    """Least-squares map from latents to state features (:func:`state_features`).

    :param weight: ``(n + 1, k)`` coefficients, bias last
    :param base_id: base env id the features are built for
    """

    weight: np.ndarray
    base_id: str | None = None

    def predict(self, z: torch.Tensor | np.ndarray) -> np.ndarray:
        """State features predicted from latents ``(..., n)``.

        :param z: latents
        :return: ``(..., k)``
        """
        z = np.asarray(torch.as_tensor(z).detach().cpu(), dtype=np.float64)
        return np.concatenate([z, np.ones((*z.shape[:-1], 1))], -1) @ self.weight


def fit_linear_probe(model: WorldModel, dataset: Any, *, max_samples: int = 4096) -> LinearProbe:
    """Fit a :class:`LinearProbe` (least squares, with bias) from encoder means to true states.

    :param model: the world model
    :param dataset: a ``TransitionDataset`` with ``state``
    :param max_samples: at most this many leading transitions are used
    :return: the probe
    """
    if getattr(dataset, "state", None) is None:
        raise ValueError("the dataset has no true states: collect it with ccmbrl.data.collect")
    obs, states = dataset.obs[:max_samples], np.asarray(dataset.state[:max_samples])
    z = encode_means(model, obs).double().cpu().numpy()
    X = np.concatenate([z, np.ones((len(z), 1))], 1)
    meta = getattr(dataset, "meta", None) or {}
    base = base_env_id(meta.get("base_env_id") or getattr(dataset, "env_id", None), default=None)
    Y = state_features(states, base)
    w, *_ = np.linalg.lstsq(X, Y, rcond=None)
    return LinearProbe(w, base)


def rollout_actions(env: gym.Env, n: int, seed: int, kind: str = "random") -> np.ndarray:
    """A fixed action sequence: seeded random actions, or ``"zero"`` (no torque / alternating).

    :param env: env whose action space is used
    :param n: length
    :param seed: seed of the random actions
    :param kind: ``"random"`` or ``"zero"``
    :return: ``(n, ...)`` env actions
    """
    if kind not in ("random", "zero"):
        raise ValueError(f"kind={kind!r} is not an action sequence kind: use 'random' or 'zero'")
    ctrl = (
        ZeroController(env.action_space) if kind == "zero" else RandomController(env.action_space)
    )
    ctrl.reset(seed)
    return np.stack([ctrl.act(None, {}) for _ in range(n)])


def true_trajectory(
    env: gym.Env,
    start_state: np.ndarray,
    actions: np.ndarray,
    *,
    seed: int | None = None,
    ignore_termination: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Observations and true states of the env driven open loop from ``start_state``.

    Stops early when the env truncates, or terminates unless ``ignore_termination`` (the physics
    of Gymnasium's classic-control envs keep integrating past termination; used for the
    cart-pole strip, whose start at π/10 lies beyond CartPole-v1's 12° limit).

    :param env: the pixel env
    :param start_state: true start state
    :param actions: env actions ``(k, ...)``
    :param seed: reset seed
    :param ignore_termination: keep stepping after ``terminated``
    :return: ``obs (T + 1, F, H, W)`` and ``states (T + 1, d)``, ``T ≤ k``
    """
    obs, info = reset_to_state(env, np.asarray(start_state, dtype=np.float64), seed=seed)
    all_obs, all_states = [obs], [np.asarray(info["state"])]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Gymnasium warns once about stepping a terminated env
        for a in actions:
            obs, _, terminated, truncated, info = env.step(a)
            all_obs.append(obs)
            all_states.append(np.asarray(info["state"]))
            if truncated or (terminated and not ignore_termination):
                break
    return np.stack(all_obs), np.stack(all_states)


def open_loop_latents(model: WorldModel, obs0: np.ndarray, actions: np.ndarray, space: gym.Space):
    """Latents ``z_0 … z_k`` predicted open loop: ``z_0`` encoded, then ``z_{t+1} = f(z_t, a_t)``.

    :param model: the world model
    :param obs0: first observation ``(F, H, W)``
    :param actions: env actions ``(k, ...)``
    :param space: the env's action space
    :return: ``(k + 1, n)`` tensor
    """
    with torch.no_grad():
        z = model.encode(torch.as_tensor(obs0).unsqueeze(0)).mean
        env = LatentModelEnv(model, space)
        zs = env.rollout(z, env.to_model(actions)[None, None])[0, 0]  # the one latent rollout
        return torch.cat([z, zs])


def prediction_error(
    model: WorldModel,
    env: gym.Env,
    *,
    k_max: int = 20,
    n_trajectories: int = 32,
    probe: LinearProbe | None = None,
    seed: int = 0,
) -> dict[str, float]:
    """k-step open-loop prediction error for k = 1 … ``k_max``.

    Start states come from the env's state sampler (seeded), actions are seeded random actions.
    ``pred_error_k`` is the mean per-pixel binary cross-entropy of the decoded ``z_k`` against
    the true observation (NaN for a model without a decoder); ``pred_state_error_k`` (with a
    ``probe``) the RMS error of the probe's state features (:func:`state_features`) of ``z_k``
    against the true state. Trajectories that terminate early contribute only the steps they
    reach.

    :param model: the world model
    :param env: its pixel env
    :param k_max: longest prediction
    :param n_trajectories: number of trajectories
    :param probe: a :class:`LinearProbe` fitted on this model
    :param seed: seed of start states and actions
    :return: ``{"pred_error_1": …, …, "pred_state_error_1": …, …}``
    """
    from ccmbrl.envs import get_state_sampler

    base = base_env_id(env)
    rng = np.random.default_rng(seed)
    starts = get_state_sampler(base)(rng, n_trajectories)
    bce = [[] for _ in range(k_max)]
    serr = [[] for _ in range(k_max)]
    for i, start in enumerate(starts):
        acts = rollout_actions(env, k_max, seed + 1000 + i)
        obs, states = true_trajectory(env, start, acts, seed=seed + i)
        T = len(obs) - 1
        if T == 0:
            continue
        zs = open_loop_latents(model, obs[0], acts[:T], env.action_space)
        per_step = torch.full((T,), math.nan, dtype=torch.float64)  # no decoder: no image error
        if model.has_decoder:
            with torch.no_grad():
                # a diverged open-loop prediction (inf/NaN latents) counts as an uninformative 0.5
                p = torch.nan_to_num(model.decode(zs[1:]).double(), nan=0.5)
            target = torch.as_tensor(obs[1:], dtype=torch.float64) / 255.0
            per_step = (
                torch.nn.functional.binary_cross_entropy(
                    p.clamp(1e-6, 1 - 1e-6), target, reduction="none"
                )
                .flatten(1)
                .mean(1)
            )
        if probe is not None:
            feat_err = probe.predict(zs[1:]) - state_features(states[1:], base)
            rms = np.sqrt(np.mean(feat_err**2, -1))
        for k in range(T):
            bce[k].append(float(per_step[k]))
            if probe is not None:
                serr[k].append(float(rms[k]))
    out = {f"pred_error_{k + 1}": float(np.mean(v)) if v else math.nan for k, v in enumerate(bce)}
    # (NaN for a model without a decoder: its predictions are latents, never images)
    serr = [[e for e in v if math.isfinite(e)] for v in serr]  # diverged latents are left out
    if probe is not None:
        out.update(
            {
                f"pred_state_error_{k + 1}": float(np.mean(v)) if v else math.nan
                for k, v in enumerate(serr)
            }
        )
    return out
