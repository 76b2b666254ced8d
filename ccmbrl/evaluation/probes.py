"""Latent probes: does a model's latent hold the true state? The first diagnostic to look at.

A model whose latent does not encode the velocity cannot swing the pendulum up, whatever the
planner (measured: docs/why-control.md). :func:`probe_r2` fits a least-squares map from latents
to the true state's features on one half of a dataset and reports the held-out R² per component;
``quadratic=True`` adds the latents' pairwise products (a frame-difference latent holds θ̇ as
``e × Δe``, which no linear map reads). :class:`ProbeCallback` logs it to TensorBoard while
:func:`ccmbrl.training.fit` runs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ccmbrl.envs import base_env_id
from ccmbrl.evaluation.protocols import state_feature_names, state_features
from ccmbrl.models.base import WorldModel

__all__ = ["ProbeCallback", "kstep_errors", "open_loop_errors", "probe_r2"]


def _latents(model: WorldModel, obs: torch.Tensor, batch: int = 1024) -> np.ndarray:
    with torch.no_grad():
        zs = [model.encode(obs[i : i + batch]).mean for i in range(0, len(obs), batch)]
    return torch.cat(zs).double().cpu().numpy()


def probe_features(z: np.ndarray, quadratic: bool = True) -> np.ndarray:
    """The features a probe regresses the true state on: the latents, with ``quadratic`` their
    pairwise products, and a constant.

    :param z: latents ``(N, n)``
    :param quadratic: add the pairwise products
    :return: features ``(N, n + n² + 1)`` (``(N, n + 1)`` without ``quadratic``)
    """
    z = np.asarray(z)
    if quadratic:
        z = np.concatenate([z, (z[:, :, None] * z[:, None, :]).reshape(len(z), -1)], 1)
    return np.concatenate([z, np.ones((len(z), 1), dtype=z.dtype)], 1)


def probe_r2(
    model: WorldModel,
    dataset: Any,
    *,
    quadratic: bool = True,
    max_samples: int = 4096,
    base_id: str | None = None,
) -> dict[str, float]:
    """Held-out R² of a least-squares probe from the encoder means to the true state features.

    The first half of (up to ``max_samples``) transitions fits the probe, the second half scores
    it; 1 is perfect, 0 no better than the mean.

    :param model: the world model
    :param dataset: a ``TransitionDataset`` with ``state``
    :param quadratic: add the latents' pairwise products to the probe's features
    :param max_samples: transitions used (the leading ones)
    :param base_id: env id, base or pixel (default: the dataset's ``meta["base_env_id"]``)
    :return: ``{"probe/r2_<feature>": R², ...}``
    """
    states = getattr(dataset, "state", None)
    if states is None:
        raise ValueError("the dataset has no true states: collect it with ccmbrl.data.collect")
    n = min(len(dataset), int(max_samples))
    if n < 8:
        raise ValueError(f"the dataset has {n} transitions: a probe needs at least 8")
    base = base_env_id(
        base_id or (getattr(dataset, "meta", None) or {}).get("base_env_id"), default=None
    )
    X = probe_features(_latents(model, torch.as_tensor(dataset.obs[:n])), quadratic)
    states = np.asarray(states[:n])
    Y = state_features(states, base)
    half = n // 2
    w, *_ = np.linalg.lstsq(X[:half], Y[:half], rcond=None)
    resid = Y[half:] - X[half:] @ w
    r2 = 1.0 - resid.var(0) / np.maximum(Y[half:].var(0), 1e-12)
    names = state_feature_names(states.shape[-1], base)
    return {f"probe/r2_{name}": float(v) for name, v in zip(names, r2)}


class ProbeCallback:
    """A :func:`ccmbrl.training.fit` callback that logs :func:`probe_r2` every ``every`` epochs.

    :param dataset: held-out ``TransitionDataset`` with true states
    :param logger: an SB3 logger (``fit``'s ``logger``); ``None`` only stores the figures
    :param every: epochs between probes
    :param quadratic: see :func:`probe_r2`
    :param dump: dump the logger at the epoch's update count after recording (``fit`` dumps its
        own records before it calls the callback; pass ``True`` when ``fit`` owns the logger)
    :param env: the model's env: also log :func:`kstep_errors` (open-loop latent and reward
        errors on the real env) at each probe
    :param k_max: their longest prediction
    """

    def __init__(
        self,
        dataset: Any,
        logger: Any = None,
        every: int = 1,
        quadratic: bool = True,
        dump: bool = False,
        env: Any = None,
        k_max: int = 10,
    ) -> None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every={every!r} must be a positive integer number of epochs")
        self.dataset, self.logger, self.every, self.quadratic = dataset, logger, every, quadratic
        self.dump, self.env, self.k_max = bool(dump), env, int(k_max)
        self.history: list[dict[str, float]] = []

    def epoch_metrics(self, epoch: int, model: WorldModel) -> dict[str, float]:
        """The probe's figures after an epoch (``fit`` logs them with the epoch's own figures).

        :param epoch: the epoch just finished
        :param model: the model
        :return: ``{"probe/r2_…": …, "kstep/…": …}``, empty on epochs that are not probed
        """
        if epoch % self.every:
            return {}
        was_training = model.training
        model.eval()
        figures = probe_r2(model, self.dataset, quadratic=self.quadratic)
        if self.env is not None:
            figures.update(kstep_errors(model, self.env, k_max=self.k_max, n_trajectories=8))
        model.train(was_training)
        self.history.append({"epoch": float(epoch), **figures})
        self._probed = epoch
        return figures

    def __call__(self, epoch: int, metrics: dict[str, float], model: WorldModel) -> None:
        """Probe after an epoch, unless ``fit`` already did through :meth:`epoch_metrics`, and
        record into :attr:`logger` when one was given.

        :param epoch: the epoch just finished
        :param metrics: the epoch's metrics
        :param model: the model
        """
        if getattr(self, "_probed", None) == epoch:
            return
        figures = self.epoch_metrics(epoch, model)
        if self.logger is not None and figures:
            for key, value in figures.items():
                self.logger.record(key, value)
            if self.dump:
                self.logger.dump(step=int(metrics.get("train/n_updates", epoch)))


def kstep_errors(
    model: WorldModel,
    env: Any,
    *,
    k_max: int = 10,
    n_trajectories: int = 16,
    seed: int = 0,
) -> dict[str, float]:
    """Open-loop latent and reward errors ``k = 1 … k_max`` steps ahead, on the real env.

    From seeded start states (the env's state sampler, then one random step so that the frame
    pair shows the start's velocity) and seeded random actions, ``z_0`` is encoded from the real
    observation and rolled out through ``transition``; at each step ``k`` the prediction is
    compared with the encoding of the real observation (mean squared error divided by the
    encoded latents' variance, so 1 is as bad as predicting their mean) and, for models with a
    reward head, the predicted reward with the env's (mean absolute error).

    :param model: the world model
    :param env: its (pixel) env
    :param k_max: longest prediction
    :param n_trajectories: trajectories
    :param seed: seed of starts and actions
    :return: ``{"kstep/latent_k": …, "kstep/reward_k": …}``
    """
    from ccmbrl.envs import get_state_sampler, reset_to_state
    from ccmbrl.evaluation.diagnostics import rollout_actions
    from ccmbrl.planning.model_env import LatentModelEnv

    if isinstance(k_max, bool) or not isinstance(k_max, int) or k_max < 1:
        raise ValueError(f"k_max={k_max!r} must be a positive integer")
    rng = np.random.default_rng(seed)
    starts = get_state_sampler(base_env_id(env))(rng, int(n_trajectories))
    pred, true, r_err = [], [], []
    for i, start in enumerate(starts):
        acts = rollout_actions(env, k_max + 1, seed + 1000 + i)
        reset_to_state(env, np.asarray(start, dtype=np.float64), seed=seed + i)
        # one step first: after a reset every frame shows the start state, so the frame pair
        # would claim rest whatever the start's velocity
        obs, _, terminated, truncated, _ = env.step(acts[0])
        acts = acts[1:]
        frames, rewards = [obs], []
        for a in acts:
            if terminated or truncated:
                break
            obs, r, terminated, truncated, _ = env.step(a)
            frames.append(obs)
            rewards.append(float(r))
        if len(rewards) < k_max:  # the env ended early: keep full-length trajectories only
            continue
        with torch.no_grad():
            enc = model.encode(torch.as_tensor(np.stack(frames))).mean  # (k + 1, n)
            latent_env = LatentModelEnv(model, env.action_space)
            a = latent_env.to_model(acts[:k_max])
            zs = latent_env.rollout(enc[:1], a[None, None])[0, 0]  # (k, n): the one rollout
            rs = []
            if getattr(model, "has_reward", False):
                before = torch.cat([enc[:1], zs[:-1]])
                rs = model.reward(before, a, zs).tolist()
        pred.append(zs)
        true.append(enc[1:])
        if rs:
            r_err.append(np.abs(np.asarray(rs) - np.asarray(rewards)))
    if not pred:
        raise ValueError("every trajectory ended before k_max steps: lower k_max")
    P, T = torch.stack(pred).double(), torch.stack(true).double()  # (N, k, n)
    scale = T.reshape(-1, T.shape[-1]).var(0).clamp(min=1e-12)
    err = ((P - T) ** 2 / scale).mean((0, 2))
    out = {f"kstep/latent_{k + 1}": float(err[k]) for k in range(k_max)}
    if r_err:
        r = np.mean(np.stack(r_err), 0)
        out.update({f"kstep/reward_{k + 1}": float(r[k]) for k in range(k_max)})
    return out


def open_loop_errors(
    model: WorldModel, dataset: Any, *, horizon: int = 40, max_segments: int = 512
) -> dict[str, float]:
    """Open-loop errors ``horizon`` steps ahead on a dataset's own trajectories (a replay
    buffer, a collected dataset): no env needed, unlike :func:`kstep_errors`.

    A segment is ``horizon`` consecutive transitions, each one's ``next_obs`` the following
    one's ``obs`` (so none crosses an episode start). From the code of its first observation the
    recorded actions are rolled out through ``transition``; the last prediction is compared with
    the code of the segment's last ``next_obs`` (mean squared error divided by the codes'
    variance, as :func:`kstep_errors`: 1 is as bad as predicting their mean), and for a model
    with a reward head the sum of the predicted rewards with the sum of the recorded ones.

    :param model: the world model (a decoupled one, FrameAE, through ``latent_transitions``)
    :param dataset: a :class:`~ccmbrl.data.TransitionDataset` with rewards, in time order
    :param horizon: transitions per segment (e.g. the planner's horizon)
    :param max_segments: segments used at most, evenly spread over the dataset
    :return: ``{"latent": …, "return_mae": …, "segments": …}`` (NaN errors when no segment fits;
        ``return_mae`` NaN for a model without a reward head)
    """
    from ccmbrl.planning.model_env import LatentModelEnv
    from ccmbrl.planning.value import latent_transitions

    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon={horizon!r} must be a positive integer: transitions per segment")
    n = len(dataset.obs)
    if n == 0:
        raise ValueError("the dataset is empty: open-loop errors need consecutive transitions")
    linked = np.zeros(n - 1, dtype=bool)  # t's next_obs is t+1's obs (same episode)
    for i in range(0, n - 1, 4096):  # in chunks: a replay buffer is memory-mapped
        j = min(i + 4096, n - 1)
        same = np.asarray(dataset.next_obs[i:j]) == np.asarray(dataset.obs[i + 1 : j + 1])
        linked[i:j] = same.reshape(j - i, -1).all(1)
    # s starts a segment when the horizon − 1 links s, …, s + horizon − 2 all hold
    broken = np.concatenate([[0], np.cumsum(~linked)])
    starts = np.arange(n - horizon + 1)
    starts = starts[broken[starts + horizon - 1] == broken[starts]]
    out = {"latent": math.nan, "return_mae": math.nan, "segments": float(len(starts))}
    if len(starts) == 0:
        return out
    starts = starts[np.linspace(0, len(starts) - 1, min(max_segments, len(starts))).astype(int)]
    lat = latent_transitions(model, dataset)
    steps = torch.as_tensor(starts)[:, None] + torch.arange(horizon)  # (S, H)
    a = lat["action"][steps]
    with torch.no_grad():
        env = LatentModelEnv(model, dataset.action_space)
        zs = env.rollout(lat["obs"][starts], a[:, None])[:, 0]  # (S, H, n): the one rollout
        scale = lat["obs"].double().var(0).clamp(min=1e-12)
        err = (zs[:, -1].double() - lat["next_obs"][steps[:, -1]].double()) ** 2 / scale
        out["latent"] = float(err.mean())
        if getattr(model, "has_reward", False):
            before = torch.cat([lat["obs"][starts][:, None], zs[:, :-1]], 1)
            predicted = model.reward(before, a, zs).sum(1)
            true = lat["reward"][steps].sum(1)
            out["return_mae"] = float((predicted.double() - true.double()).abs().mean())
    return out
