"""A learned terminal value for planning: what the return is worth after the horizon.

A planner that looks ``H`` steps ahead sees nothing of a reward that lies further away: on a
sparse task (Acrobot's swing-up, a mountain car's flag) every sampled plan then predicts the
same return and the search has no direction (docs/why-control.md §7). :class:`LatentValue`
estimates the discounted return-to-go of a latent, ``V(z) = max_a Q(z, a)``; the planner's
objective adds it at the end of each plan (``RewardObjective(model, terminal_value=value)``),
as TD-MPC does.

The value is learned from the *data's* transitions, encoded by the model once, not from the
model's rollouts: fitted Q-iteration with twin Q-networks, the smaller of the two target
values (clipped double Q, TD3) and Polyak-averaged target networks. The max over actions is
taken over a fixed set of candidate actions (the one-hot choices of a Discrete space, a
scrambled Sobol set and the centre of a Box), which for the one- to three-dimensional actions
of the built-in envs needs no actor network.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from ccmbrl.planning.model_env import ModelActionSpace

__all__ = [
    "VALUE_FIT_KEYS",
    "VALUE_HEADS",
    "VALUE_NET_KEYS",
    "LatentValue",
    "fit_value",
    "latent_transitions",
    "split_value_kwargs",
]


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def candidate_actions(actions: ModelActionSpace, n: int = 16, seed: int = 0) -> torch.Tensor:
    """The fixed model-space actions a value's max is taken over.

    :param actions: the model-side action space
    :param n: candidates for a Box (a scrambled Sobol set, plus the centre); a Discrete space
        always gives its ``dim`` one-hot choices
    :param seed: the Sobol scrambling's seed
    :return: candidates ``(K, m)``
    """
    if actions.discrete:
        return torch.eye(actions.dim)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"candidates={n!r} must be a whole number >= 2, e.g. 16")
    sobol = torch.quasirandom.SobolEngine(actions.dim, scramble=True, seed=seed)
    box = actions.low + (actions.high - actions.low) * sobol.draw(int(n) - 1)
    centre = torch.full((1, actions.dim), 0.5 * (actions.low + actions.high))
    return torch.cat([centre, box.to(torch.float32)])


#: How :class:`LatentValue` answers ``value(z)``: a state-value network regressed on the Q-max
#: (``"v"``, one small network per latent: what a planner can afford on thousands of plans), or
#: the max over the candidate actions of the twin Q-networks itself (``"max_q"``, exact, about
#: ``2 × candidates`` times the cost).
VALUE_HEADS = ("v", "max_q")


#: The :class:`LatentValue` constructor's options, and :func:`fit_value`'s options of one fit:
#: the two halves of an agent's ``value_kwargs`` (:func:`split_value_kwargs`).
VALUE_NET_KEYS = ("discount", "hidden", "layers", "candidates", "head")
VALUE_FIT_KEYS = ("batch_size", "lr", "tau", "bound_targets")


def split_value_kwargs(kwargs: dict[str, Any] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split a value's options into the network's (:data:`VALUE_NET_KEYS`, what
    :class:`LatentValue` is built with) and the fit's (:data:`VALUE_FIT_KEYS`, what every
    :func:`fit_value` call of it takes).

    :param kwargs: the options (``None``: none)
    :return: ``(network options, fit options)``
    """
    kwargs = {} if kwargs is None else kwargs
    if not isinstance(kwargs, dict):
        raise ValueError(
            f"value_kwargs={kwargs!r} must be a dict of value options, e.g. "
            '{"hidden": 128, "candidates": 8}'
        )
    unknown = sorted(set(kwargs) - set(VALUE_NET_KEYS) - set(VALUE_FIT_KEYS))
    if unknown:
        raise ValueError(
            f"value_kwargs has {unknown[0]!r}, which is not a value option: use any of "
            f"{VALUE_NET_KEYS + VALUE_FIT_KEYS}"
        )
    net = {k: v for k, v in kwargs.items() if k in VALUE_NET_KEYS}
    fit = {k: v for k, v in kwargs.items() if k in VALUE_FIT_KEYS}
    return net, fit


class LatentValue(nn.Module):
    """Twin ``Q(z, a)`` on a world model's latents, and the value ``V(z) ≈ max_a min(Q1, Q2)``.

    Inputs are standardised with the training latents' mean and standard deviation (kept as
    buffers), so latents of any scale train alike. Build and train one with :func:`fit_value`.

    :param latent_dim: the latent size ``n``
    :param actions: the model-side action space (``ModelActionSpace.of(env.action_space)``)
    :param discount: the discount γ the value is the return of
    :param hidden: width of each network's hidden layers
    :param layers: hidden layers per network
    :param candidates: candidate actions of a Box's max (:func:`candidate_actions`)
    :param head: what ``value(z)`` evaluates, one of :data:`VALUE_HEADS`
    """

    def __init__(
        self,
        latent_dim: int,
        actions: ModelActionSpace,
        *,
        discount: float = 0.99,
        hidden: int = 256,
        layers: int = 2,
        candidates: int = 16,
        head: str = "v",
    ) -> None:
        super().__init__()
        if head not in VALUE_HEADS:
            raise ValueError(f"head={head!r} is unknown: use one of {VALUE_HEADS}")
        for name, v in (("latent_dim", latent_dim), ("hidden", hidden), ("layers", layers)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}={v!r} must be a whole number >= 1")
        if not (isinstance(discount, (int, float)) and 0.0 < float(discount) < 1.0):
            raise ValueError(
                f"discount={discount!r} must be in (0, 1): a value of γ = 1 on a task that "
                "does not end is infinite; use e.g. 0.99"
            )
        self.latent_dim, self.actions, self.discount = int(latent_dim), actions, float(discount)
        sizes = [self.latent_dim + actions.dim, *[int(hidden)] * int(layers), 1]
        self.q1, self.q2 = _mlp(sizes), _mlp(sizes)
        self.v = _mlp([self.latent_dim, *sizes[1:]])
        self.head = head
        self.register_buffer("z_mean", torch.zeros(self.latent_dim))
        self.register_buffer("z_std", torch.ones(self.latent_dim))
        self.register_buffer("candidates", candidate_actions(actions, candidates))
        #: whether :func:`fit_value` has trained it; an unfitted value is worth 0 everywhere,
        #: so an agent plans on the return alone until its first fit
        self.register_buffer("fitted", torch.tensor(False))

    def q(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both Q-values of latents and model-space actions.

        :param z: latents ``(..., n)``
        :param a: actions ``(..., m)``
        :return: ``(Q1, Q2)``, each ``(...)``
        """
        x = torch.cat([(z - self.z_mean) / self.z_std, a.to(z.dtype)], -1)
        return self.q1(x)[..., 0], self.q2(x)[..., 0]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """The value of latents (0 before the first fit): the state-value network, or with
        ``head="max_q"`` the best candidate action's smaller Q (:meth:`max_q`).

        :param z: latents ``(..., n)``
        :return: values ``(...)``
        """
        self._check(z)
        if not bool(self.fitted):
            return z.new_zeros(z.shape[:-1])
        if self.head == "max_q":
            return _best(self, z).values
        return self.v((z - self.z_mean) / self.z_std)[..., 0]

    def max_q(self, z: torch.Tensor) -> torch.Tensor:
        """The best candidate action's smaller Q: what the state-value network regresses on.

        :param z: latents ``(..., n)``
        :return: values ``(...)``
        """
        self._check(z)
        return _best(self, z).values

    def best_action(self, z: torch.Tensor) -> torch.Tensor:
        """The candidate action of the highest (smaller) Q: the value's own greedy policy.

        :param z: latents ``(..., n)``
        :return: model-space actions ``(..., m)``
        """
        self._check(z)
        return self.candidates[_best(self, z).indices]

    def _check(self, z: torch.Tensor) -> None:
        if z.shape[-1] != self.latent_dim:
            raise ValueError(
                f"latents of size {z.shape[-1]} given to a value of latent_dim="
                f"{self.latent_dim}: fit the value on the model that plans with it"
            )


def _best(value: LatentValue, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    c = value.candidates.to(z.dtype)
    zz = z.unsqueeze(-2).expand(*z.shape[:-1], len(c), z.shape[-1])
    q1, q2 = value.q(zz, c.expand(*z.shape[:-1], *c.shape))
    return torch.minimum(q1, q2).max(-1)


def latent_transitions(model: Any, dataset: Any, chunk: int = 1024) -> dict[str, torch.Tensor]:
    """A dataset's transitions as the model's latents (detached): ``obs``, ``next_obs`` latents,
    model-space ``action``, ``reward`` and ``terminated``.

    A decoupled model (``model.latent_transitions``, FrameAE) encodes them as its inner dynamics
    sees them (the previous action included); any other model by its encoder's mean.

    :param model: a trained world model
    :param dataset: a ``TransitionDataset`` of the model's env, with rewards
    :param chunk: transitions encoded at a time
    :return: tensors of first dimension N
    """
    from ccmbrl._training_inputs import dataset_tensors

    decoupled = callable(getattr(model, "latent_transitions", None))
    if getattr(model, "is_recurrent", False) and not decoupled:
        raise TypeError(
            f"{type(model).__name__} is recurrent: it plans from a filtered belief, not from the "
            "encoder's latent of one observation, so a value of encoder latents would not fit "
            "its plans; give it latent_transitions(data) -> the latents it plans in"
        )
    data = dataset_tensors(model, dataset)
    if data.get("reward") is None:
        raise ValueError(
            "the dataset has no rewards: a value is the return-to-go, so collect the data with "
            "rewards (ccmbrl.data.collect records them)"
        )
    if data.get("terminated") is None:
        data["terminated"] = torch.zeros(len(data["obs"]), dtype=torch.bool)
    was_training = model.training
    model.eval()
    try:
        if decoupled:
            out = model.latent_transitions(data, chunk=chunk)
        else:
            with torch.no_grad():
                out = {
                    key: torch.cat(
                        [
                            model.encode(data[key][i : i + chunk]).mean
                            for i in range(0, len(data[key]), chunk)
                        ]
                    )
                    for key in ("obs", "next_obs")
                }
            out.update(action=data["action"])
    finally:
        model.train(was_training)
    out.update(reward=data["reward"], terminated=data["terminated"])
    return {key: torch.as_tensor(v).detach().cpu() for key, v in out.items()}


def fit_value(
    model: Any,
    dataset: Any,
    *,
    discount: float = 0.99,
    steps: int = 20_000,
    batch_size: int = 256,
    lr: float = 3e-4,
    tau: float = 0.005,
    hidden: int = 256,
    layers: int = 2,
    candidates: int = 16,
    head: str = "v",
    bound_targets: bool = False,
    seed: int | None = 0,
    progress_bar: bool = False,
    value: LatentValue | None = None,
) -> tuple[LatentValue, dict[str, float]]:
    """Learn a :class:`LatentValue` of a trained model's latents from a dataset's transitions.

    Fitted Q-iteration on the encoded transitions (:func:`latent_transitions`): the target of
    ``Q_i(z, a)`` is ``r + γ (1 − terminated) max_a' min_j Q̄_j(z', a')``, where ``Q̄`` are
    Polyak averages (``tau``) of the Q-networks. The reward is the data's (the env's own). The
    state-value network is regressed on ``max_a min_j Q_j(z, a)`` in the same steps.
    Given ``value``, its weights are trained further in place (an agent's refits: a few steps
    on the grown buffer instead of a fit from scratch); its discount and sizes are kept, and
    its input standardisation is re-read from this data.

    :param model: a trained world model (it is not changed)
    :param dataset: a ``TransitionDataset`` of the model's env, with rewards
    :param discount: the value's discount γ in (0, 1)
    :param steps: gradient steps
    :param batch_size: transitions per step
    :param lr: Adam's learning rate
    :param tau: Polyak rate of the target networks
    :param hidden: width of the Q-networks' hidden layers
    :param layers: hidden layers per Q-network
    :param candidates: candidate actions of a Box's max
    :param head: what the value answers, one of :data:`VALUE_HEADS`
    :param bound_targets: clip the bootstrapped ``max Q̄(z')`` of every target to the returns
        the data's rewards allow, ``[min(r_min, r_min / (1 − γ)), max(r_max, r_max / (1 − γ))]``
        (an episode of one step or one that never ends): the max over candidate actions,
        bootstrapped, otherwise inflates the value past any return the rewards can add up to
    :param seed: seed of the weights and the batches (``None``: torch's global generator)
    :param progress_bar: a tqdm bar over the steps
    :param value: a value to continue (``None``: a new one, built from the arguments above)
    :return: the value (in eval mode; a new one on the CPU) and facts of the fit: ``td_loss``
        and ``v_loss`` (the Q-networks' and the state-value network's, means over the last
        tenth of the steps), ``value_mean`` / ``value_min`` / ``value_max`` on the training
        latents
    """
    for name, v in (("steps", steps), ("batch_size", batch_size)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name}={v!r} must be a whole number >= 1")
    if not (isinstance(tau, (int, float)) and 0.0 < float(tau) <= 1.0):
        raise ValueError(f"tau={tau!r} must be in (0, 1], e.g. 0.005")
    if not (isinstance(lr, (int, float)) and float(lr) > 0.0):
        raise ValueError(f"lr={lr!r} must be > 0, e.g. 3e-4")
    if not isinstance(bound_targets, (bool, np.bool_)):
        raise ValueError(f"bound_targets={bound_targets!r} must be True or False")
    data = latent_transitions(model, dataset)
    z, a, z2 = data["obs"].float(), data["action"].float(), data["next_obs"].float()
    r = data["reward"].float().reshape(len(z))
    alive = 1.0 - data["terminated"].float().reshape(len(z))
    for name, x in (("latents", z), ("next latents", z2), ("rewards", r)):
        if not torch.isfinite(x).all():
            raise ValueError(f"the dataset's {name} contain NaN or inf: check the model and data")
    actions = ModelActionSpace.of(dataset.action_space)
    gen = torch.Generator().manual_seed(int(seed)) if seed is not None else None
    if value is None:
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(int(seed))
            value = LatentValue(z.shape[-1], actions, discount=discount, hidden=hidden,
                                layers=layers, candidates=candidates, head=head)  # fmt: skip
    elif not isinstance(value, LatentValue):
        raise TypeError(f"value={value!r} is not a LatentValue: pass one, or None for a new one")
    elif value.latent_dim != z.shape[-1] or value.actions != actions:
        raise ValueError(
            f"value has latent_dim={value.latent_dim} and actions {value.actions}, the data "
            f"{z.shape[-1]} and {actions}: continue a value of this model and env, or pass None"
        )
    device = value.z_mean.device
    z, a, z2, r, alive = (x.to(device) for x in (z, a, z2, r, alive))
    lo, hi = -float("inf"), float("inf")
    if bound_targets:
        horizon = 1.0 / (1.0 - value.discount)
        r_min, r_max = float(r.min()), float(r.max())
        lo, hi = min(r_min, r_min * horizon), max(r_max, r_max * horizon)
    value.z_mean.copy_(z.mean(0))
    value.z_std.copy_(z.std(0).clamp_min(1e-6))
    value.fitted.fill_(True)  # the targets below bootstrap from its own (target) values
    value.train()
    target = copy.deepcopy(value).requires_grad_(False)
    opt = torch.optim.Adam(value.parameters(), lr=float(lr))
    bar = range(int(steps))
    if progress_bar:
        from tqdm.auto import tqdm

        bar = tqdm(bar, desc="value", unit="step")
    params, target_params = list(value.parameters()), list(target.parameters())
    losses = []
    for _ in bar:
        idx = torch.randint(len(z), (int(batch_size),), generator=gen).to(device)
        zb = z[idx]
        with torch.no_grad():
            bootstrap = target.max_q(z2[idx]).clamp(lo, hi)
            y = r[idx] + value.discount * alive[idx] * bootstrap
            v_target = value.max_q(zb)
        q1, q2 = value.q(zb, a[idx])
        td = nn.functional.mse_loss(q1, y) + nn.functional.mse_loss(q2, y)
        v = value.v((zb - value.z_mean) / value.z_std)[..., 0]
        v_loss = nn.functional.mse_loss(v, v_target)
        opt.zero_grad(set_to_none=True)
        (td + v_loss).backward()
        opt.step()
        with torch.no_grad():  # one fused Polyak update of all target weights
            torch._foreach_lerp_(target_params, params, float(tau))
        losses.append((float(td.detach()), float(v_loss.detach())))
    value.eval()
    with torch.no_grad():
        v = torch.cat([value(z[i : i + 4096]) for i in range(0, len(z), 4096)])
    tail = np.mean(losses[-max(1, len(losses) // 10) :], 0)
    info = dict(td_loss=float(tail[0]), v_loss=float(tail[1]), value_mean=float(v.mean()),
                value_min=float(v.min()), value_max=float(v.max()))  # fmt: skip
    return value, info
