"""A world model for state observations: an ensemble of residual MLPs with reward and
termination heads (PETS-style), so ccmbrl is a model-based agent for any Box-observation env."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from ccmbrl.models.base import WorldModel, register_model

_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def mlp(sizes: list[int], activation: str = "silu", members: int = 1) -> nn.Module:
    """A plain MLP (``members == 1``) or a batched ensemble of ``members`` MLPs.

    :param sizes: layer widths, input first, output last
    :param activation: hidden activation (``"silu"``, ``"relu"``, ``"tanh"``, ``"elu"``)
    :param members: ensemble size; the ensemble maps ``(E, ..., in)`` to ``(E, ..., out)``
    :return: the module
    """
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation={activation!r} is unknown: use one of {sorted(_ACTIVATIONS)}")
    if members == 1:
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(sizes) - 2:
                layers.append(_ACTIVATIONS[activation]())
        return nn.Sequential(*layers)
    return _Ensemble(sizes, activation, members)


class _Ensemble(nn.Module):
    """``members`` independent MLPs evaluated in one batched matmul per layer."""

    def __init__(self, sizes: list[int], activation: str, members: int) -> None:
        super().__init__()
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(members, a, b)
            for e in range(members):  # nn.Linear's init, per member
                nn.init.kaiming_uniform_(w[e].T, a=5**0.5)
            self.weights.append(nn.Parameter(w))
            self.biases.append(
                nn.Parameter(torch.empty(members, 1, b).uniform_(-(a**-0.5), a**-0.5))
            )
        self.act = _ACTIVATIONS[activation]()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[1:-1]
        h = x.reshape(x.shape[0], -1, x.shape[-1])
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = self.act(h)
        return h.reshape(h.shape[0], *lead, h.shape[-1])


@register_model
class MLP(WorldModel):
    """State-observation world model: the latent is the observation itself.

    ``transition(z, a) = z + σ_Δ · mean_e g_e((z − μ)/σ, a)`` with ``g_e`` the ``ensemble``
    members (residual MLPs on normalised inputs; the normalisation is set from the data by
    :meth:`prepare`); ``reward(z, a, z')`` and ``continuation(z, a, z')`` are MLP heads, so the
    planner can optimise the env's own return. Each member is trained on every batch from its own
    initialisation (their mean is a lower-variance predictor, as in PETS' ensembles). Latents are
    unbounded observations, so :meth:`encode` is a point mass at the observation.

    :param obs_shape: ``(d,)`` observation shape
    :param action_dim: model-side action size ``m``
    :param latent_dim: must equal ``d`` when given (the latent is the observation)
    :param hidden: width of the dynamics network's hidden layers
    :param layers: hidden layers per network
    :param head_hidden: width of the reward and termination heads' hidden layers (``None``:
        ``hidden``); planning evaluates the heads on every candidate, so a narrow head is cheap
    :param ensemble: number of dynamics members
    :param activation: hidden activation
    :param reward: learn a reward head
    :param termination: learn a termination head (for envs that terminate, e.g. CartPole)
    :param reward_weight: weight of the (normalised) reward loss
    :param known_reward: a base env id whose :class:`ccmbrl.tasks.Task` supplies the reward and
        termination of a step (``reward_fn``, ``termination_fn``): plan on those instead of
        learned heads (no heads are built). :meth:`task_defaults` sets it where the task has
        them (MountainCar: its +100 flag is never in random-exploration data, so a head learns
        ``−0.1 a²`` and the planner never leaves the valley)
    """

    #: The recipe of :func:`ccmbrl.recipes.train_model` (measured on the pendulum: 100 epochs of
    #: 15,000 transitions bring the normalised one-step error to 5e-4, where planning on the
    #: model reaches the physical limit; 40 epochs leave 3e-3 and lose a third of it).
    train_defaults = {"epochs": 100, "batch_size": 256, "lr": 1e-3}
    obs_ndim = 1  # for_spaces takes flat state observations

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        latent_dim: int | None = None,
        *,
        hidden: int = 128,
        layers: int = 2,
        head_hidden: int | None = None,
        ensemble: int = 1,
        activation: str = "silu",
        reward: bool = True,
        termination: bool = False,
        reward_weight: float = 1.0,
        known_reward: str | None = None,
    ) -> None:
        obs_shape = tuple(int(s) for s in obs_shape)
        if len(obs_shape) != 1:
            raise ValueError(
                f"obs_shape={obs_shape} is not a flat state shape (d,): MLP models state "
                "observations; for pixels use E2C or the default pixel model"
            )
        d = obs_shape[0]
        if latent_dim is not None and int(latent_dim) != d:
            raise ValueError(f"latent_dim={latent_dim} must equal the observation size {d}")
        super().__init__(obs_shape, action_dim, d)
        head_hidden = hidden if head_hidden is None else head_hidden
        for name, value in (
            ("hidden", hidden),
            ("layers", layers),
            ("head_hidden", head_hidden),
            ("ensemble", ensemble),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}={value!r} must be a positive integer")
        if not float(reward_weight) >= 0.0:
            raise ValueError(f"reward_weight={reward_weight!r} must be >= 0")
        self.hidden, self.layers, self.ensemble = int(hidden), int(layers), int(ensemble)
        self.head_hidden = int(head_hidden)
        self.activation = activation
        self.with_reward, self.with_termination = bool(reward), bool(termination)
        self.reward_weight = float(reward_weight)
        self.known_reward = known_reward
        self._task_fns = None
        if known_reward is not None:
            from ccmbrl.tasks import get_task

            task = get_task(known_reward)
            if task.reward_fn is None:
                raise ValueError(
                    f"known_reward={known_reward!r}: that task has no reward_fn; pass "
                    "known_reward=None to learn a reward head"
                )
            self._task_fns = (task.reward_fn, task.termination_fn)
            # the known functions replace the heads
            self.with_reward = False
            self.with_termination = False
        m = self.action_dim
        self.dynamics = mlp([d + m, *[self.hidden] * self.layers, d], activation, self.ensemble)
        if self.with_reward:
            self.reward_head = mlp([2 * d + m, *[self.head_hidden] * self.layers, 1], activation)
        if self.with_termination:
            head = [2 * d + m, *[self.head_hidden] * self.layers, 1]
            self.termination_head = mlp(head, activation)
        for name in ("obs_mean", "delta_mean", "reward_mean"):
            self.register_buffer(name, torch.zeros(d if "reward" not in name else ()))
        for name in ("obs_std", "delta_std", "reward_std"):
            self.register_buffer(name, torch.ones(d if "reward" not in name else ()))

    @property
    def has_reward(self) -> bool:  # type: ignore[override]
        """Whether the model predicts rewards (a head, or the task's known reward)."""
        return self.with_reward or self._task_fns is not None

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def task_defaults(cls, task: Any) -> dict[str, Any]:
        """A termination head for envs that terminate.

        :param task: the env's :class:`ccmbrl.tasks.Task` or ``None``
        :return: ``{"termination": task.terminates}``, plus ``known_reward`` where the task
            has a ``reward_fn``
        """
        if task is None:
            return {}
        known = {} if task.reward_fn is None else {"known_reward": task.base_id}
        return {"termination": bool(task.terminates), **known}

    def config(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments."""
        return {
            **super().config(),
            "hidden": self.hidden,
            "layers": self.layers,
            "head_hidden": self.head_hidden,
            "ensemble": self.ensemble,
            "activation": self.activation,
            "reward": self.with_reward,
            "termination": self.with_termination,
            "reward_weight": self.reward_weight,
            "known_reward": self.known_reward,
        }

    # -- the interface -----------------------------------------------------------------------
    def prepare(self, data: Mapping[str, torch.Tensor]) -> None:
        """Set the input, output and reward normalisation from the training data.

        :param data: the dataset's tensors (``obs``, ``next_obs``, ``reward``)
        """
        obs = data["obs"].double()
        delta = data["next_obs"].double() - obs
        self.obs_mean.copy_(obs.mean(0))
        self.obs_std.copy_(obs.std(0).clamp(min=1e-6))
        self.delta_mean.copy_(delta.mean(0))
        self.delta_std.copy_(delta.std(0).clamp(min=1e-6))
        if data.get("reward") is not None:
            r = data["reward"].double()
            self.reward_mean.copy_(r.mean())
            self.reward_std.copy_(r.std().clamp(min=1e-6) if len(r) > 1 else torch.ones(()))

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """A point mass at the observation (float32).

        :param obs: observations ``(..., d)``
        :return: Normal with batch shape ``(..., d)``
        """
        z = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if z.shape[-1:] != self.obs_shape:
            raise ValueError(
                f"observation shape {tuple(z.shape)} does not end in the model's obs_shape "
                f"{self.obs_shape}: pass observations of the env the model was built for"
            )
        return torch.distributions.Normal(z, torch.full_like(z, 1e-6), validate_args=False)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """The observation itself (the latent is the observation).

        :param z: latents
        :return: ``z``
        """
        return z

    def _members(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Normalised deltas of every member, ``(E, ..., d)`` (``E = 1`` without an ensemble)."""
        x = torch.cat([(z - self.obs_mean) / self.obs_std, a.to(z.dtype)], -1)
        if self.ensemble == 1:
            return self.dynamics(x).unsqueeze(0)
        return self.dynamics(x.unsqueeze(0).expand(self.ensemble, *x.shape))

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Mean next observation over the ensemble.

        :param z: latents ``(..., d)``
        :param a: model-space actions ``(..., m)``
        :return: next latents ``(..., d)``
        """
        delta = self._members(z, a).mean(0)
        return z + self.delta_mean + self.delta_std * delta

    def _head_input(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        zn, zn1 = (z - self.obs_mean) / self.obs_std, (z_next - self.obs_mean) / self.obs_std
        return torch.cat([zn, a.to(z.dtype), zn1], -1)

    def reward(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Predicted reward ``(...)`` of the step ``z --a--> z_next``.

        :param z: latents ``(..., d)``
        :param a: model-space actions ``(..., m)``
        :param z_next: next latents ``(..., d)``
        :return: rewards
        """
        if self._task_fns is not None:
            return self._task_fns[0](z, a, z_next).to(z_next.dtype)
        if not self.with_reward:
            return super().reward(z, a, z_next)
        out = self.reward_head(self._head_input(z, a, z_next))[..., 0]
        return self.reward_mean + self.reward_std * out

    def continuation(
        self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor
    ) -> torch.Tensor | None:
        """Predicted probability of not terminating, or ``None`` without a termination head.

        :param z: latents ``(..., d)``
        :param a: model-space actions ``(..., m)``
        :param z_next: next latents ``(..., d)``
        :return: probabilities ``(...)``
        """
        if self._task_fns is not None and self._task_fns[1] is not None:
            return 1.0 - self._task_fns[1](z, a, z_next).to(z_next.dtype)
        if not self.with_termination:
            return None
        return torch.sigmoid(-self.termination_head(self._head_input(z, a, z_next))[..., 0])

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
        """Normalised delta MSE of every member, plus the reward and termination losses.

        :param batch: ``obs``, ``action``, ``next_obs`` and (for the heads) ``reward``,
            ``terminated``
        :return: ``(loss, info)``
        """
        z = batch["obs"].to(torch.float32)
        z_next = batch["next_obs"].to(torch.float32)
        a = batch["action"]
        target = (z_next - z - self.delta_mean) / self.delta_std
        dyn = (self._members(z, a) - target).pow(2).mean()
        loss = dyn
        info: dict[str, Any] = {"train/dynamics_mse": dyn.item()}
        if self.with_reward:
            if batch.get("reward") is None:
                raise ValueError("the batch has no 'reward': collect data with rewards")
            pred = self.reward_head(self._head_input(z, a, z_next))[..., 0]
            target_r = (batch["reward"].to(z.dtype) - self.reward_mean) / self.reward_std
            r_loss = (pred - target_r).pow(2).mean()
            loss = loss + self.reward_weight * r_loss
            info["train/reward_mse"] = r_loss.item()
        if self.with_termination:
            if batch.get("terminated") is None:
                raise ValueError("the batch has no 'terminated': collect data with terminations")
            logits = self.termination_head(self._head_input(z, a, z_next))[..., 0]
            t_loss = nn.functional.binary_cross_entropy_with_logits(
                logits, batch["terminated"].to(z.dtype)
            )
            loss = loss + t_loss
            info["train/termination_bce"] = t_loss.item()
        info["_z"] = z
        return loss, info
