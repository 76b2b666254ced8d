"""Embed to Control (Watter et al. 2015): its objective on the frame code (the default, which
controls) or on the paper's conv stacks, with both transition forms."""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import torch
from torch import nn

from ccmbrl.models.base import register_model
from ccmbrl.models.frame_ae import FrameAE, frame_layout
from ccmbrl.models.nets import (
    ARCHITECTURES,
    ConvDecoder,
    ConvEncoder,
    ConvWorldModel,
    bernoulli_nll,
    resolve_architecture,
    transition_mlp,
)

TRANSITION_FORMS = ("full", "rank1")
#: ``"joint"``: every term trains the encoder (the paper's); ``"stop"``: the prior, prediction
#: and transition terms see its outputs as constants, so it is trained by reconstruction alone;
#: ``"auto"``: ``"stop"`` for the frame code, ``"joint"`` for the paper's conv stacks.
TRANSITION_GRADIENTS = ("auto", "joint", "stop")
#: E2C's architectures: the paper's conv stacks (``"auto"`` picks one by image size) and
#: ``"frames"``, FrameAE's per-frame keypoint encoder and decoder under E2C's objective.
E2C_ARCHITECTURES = (*ARCHITECTURES, "frames")
#: The frame-code settings ``architecture="frames"`` takes from the env's configuration space
#: (:func:`ccmbrl.models.frame_ae.frame_layout`).
FRAME_LAYOUT_KEYS = ("position_dim", "circle", "velocity")
#: The further frame-code settings ``architecture="frames"`` stores (``config``).
FRAME_CODE_KEYS = (*FRAME_LAYOUT_KEYS, "velocity_scale")
JACOBIANS = ("model", "autograd")
#: E2C's default architecture: the frame code, the one measured to swing up where the paper's
#: conv stack does not (docs/why-control.md §9); the paper's own stacks are
#: ``architecture="auto"`` (by image size), ``"pendulum"``, ``"cartpole"`` or ``"generic"``.
DEFAULT_ARCHITECTURE = "frames"
#: ``posterior_std="auto"``: the frame code's fixed posterior spread (a learned one is pulled to
#: the prior's 1 and blurs the decoder's input, §9); the conv stacks learn theirs per input.
FRAMES_POSTERIOR_STD = 0.05

#: Per-architecture defaults (paper appendix and REFERENCE.md): latent size and the KL weight λ of
#: the transition term. Training settings live in the recipes (``ccmbrl.recipes``) and the sweep
#: presets (``ccmbrl.sweep.PRESETS``).
PRESETS: dict[str, dict[str, Any]] = {
    "pendulum": {"latent_dim": 2, "lam": 0.45},
    "cartpole": {"latent_dim": 4, "lam": 1.0},
    "generic": {"latent_dim": 4, "lam": 0.45},
    "frames": {"lam": 0.45},  # the latent size follows from the frame code
}

#: The recipes of :func:`ccmbrl.recipes.train_model` per kind of architecture. The conv stacks:
#: small batches and a large step, the only setting measured here that leaves E2C's mean-image
#: plateau within a 2-core budget (docs/results.md; the paper's batch 256 / lr 3e-4 stalls for the
#: whole budget). The frame code: FrameAE's autoencoder budget, with which it swings up (§9).
TRAIN_DEFAULTS: dict[str, Mapping[str, Any]] = {
    "conv": MappingProxyType({"epochs": 10, "batch_size": 32, "lr": 2e-3}),
    "frames": MappingProxyType({"epochs": 15, "batch_size": 128, "lr": 1e-3}),
}


@register_model
class E2C(ConvWorldModel):
    """Embed to Control: a VAE with locally linear latent dynamics ``z' = A(z)z + B(z)a + o(z)``.

    Loss (per batch mean): Bernoulli cross-entropy of ``o_t`` and of the predicted ``o_{t+1}``,
    ``KL(q(z_t) ‖ N(0, I))`` and ``λ·KL(q̂(z_{t+1}) ‖ q(z_{t+1}|o_{t+1}))``, where the prediction
    ``q̂ = N(A μ + B a + o, A Σ Aᵀ)`` pushes the encoder's covariance through the dynamics (Watter).

    :param obs_shape: ``(frames, H, W)``
    :param action_dim: model-side action size ``m``
    :param latent_dim: latent size ``n`` (default: the architecture's preset; ``"frames"``: the
        frame code's size)
    :param architecture: ``"frames"`` (the default: FrameAE's per-frame keypoint code as the
        posterior mean, the architecture that controls), or one of the paper's conv stacks:
        ``"auto"`` (pendulum for 48×48, cart-pole for 80×80, else generic), ``"pendulum"``,
        ``"cartpole"`` or ``"generic"``. The paper's exact model is ``architecture="auto"``
        (its posterior spread and gradients then follow the paper: see ``posterior_std`` and
        ``transition_gradient``)
    :param transition_form: ``"full"`` (an n×n ``A = I + head(z)``, as the paper's code) or
        ``"rank1"`` (``A = I + v rᵀ``, as Watter et al.)
    :param jacobian: what :meth:`linearize` returns: ``"model"`` (the explicit ``A(z), B(z)``
        heads, as the paper's code) or ``"autograd"`` (the true Jacobians of :meth:`transition`)
    :param lam: weight λ of the transition KL (default: the preset, 0.45 for the pendulum)
    :param hidden: width of the transition MLP's two hidden layers
    :param position_dim: ``architecture="frames"`` only: size of the per-frame position code
        (``None``: from the env's configuration space, :func:`~ccmbrl.models.frame_ae.frame_layout`)
    :param circle: ``"frames"`` only: the position code on the unit circle (a rotor)
    :param velocity: ``"frames"`` only: ``"difference"`` or ``"angle"`` (as :class:`FrameAE`)
    :param velocity_scale: ``"frames"`` only: scale of the velocity in the latent (as
        :class:`FrameAE`, whose default is 4); with the isotropic latent cost ``|z − z_g|²`` it
        sets how much the planner weighs the velocity against the position (1: about as much as
        the position, the setting that swings up)
    :param posterior_std: ``"frames"`` only: a fixed posterior standard deviation of every
        latent dimension, or ``None`` for a learned one per dimension; ``"auto"``:
        :data:`FRAMES_POSTERIOR_STD` for the frame code (the conv stacks always learn theirs)
    :param transition_gradient: ``"joint"`` (the paper's: every term of the bound trains the
        encoder) or ``"stop"`` (the prior KL, the prediction and the transition KL see the
        encoder's outputs as constants and train the transition, the decoder and the posterior
        spread only: the encoder is trained by reconstruction alone, as FrameAE's, which keeps
        the state in the code); ``"auto"``: ``"stop"`` for the frame code, ``"joint"`` for the
        conv stacks. The controllability regulariser reaches the encoder either way, through
        ``A(z), B(z)`` at the posterior means

    With ``architecture="frames"`` the posterior mean is FrameAE's code of the last two frames
    (each frame encoded on its own by spatial-softmax keypoints; the velocity is the code's
    frame difference or the angle turned), with a learned, state-independent posterior standard
    deviation per latent dimension, and the decoder reconstructs the pooled, blurred frames from
    the latent; E2C's objective (both reconstructions, the prior KL and the transition KL)
    and its locally linear transition are unchanged. The frame parts are a
    :class:`FrameAE` held as :attr:`frames` (its inner dynamics are unused).
    """

    #: The recipe of :func:`ccmbrl.recipes.train_model` of the default architecture; an instance
    #: of a conv stack carries :data:`TRAIN_DEFAULTS` ``["conv"]`` instead.
    train_defaults = TRAIN_DEFAULTS["frames"]

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        latent_dim: int | None = None,
        *,
        architecture: str = DEFAULT_ARCHITECTURE,
        transition_form: str = "full",
        jacobian: str = "model",
        lam: float | None = None,
        hidden: int = 100,
        position_dim: int | None = None,
        circle: bool = False,
        velocity: str = "difference",
        posterior_std: float | str | None = "auto",
        transition_gradient: str = "auto",
        velocity_scale: float = 1.0,
    ) -> None:
        if transition_gradient not in TRANSITION_GRADIENTS:
            raise ValueError(
                f"transition_gradient={transition_gradient!r} is unknown: choose one of "
                f"{TRANSITION_GRADIENTS}"
            )
        frame_code = architecture == "frames"
        if transition_gradient == "auto":
            transition_gradient = "stop" if frame_code else "joint"
        if posterior_std == "auto":
            posterior_std = FRAMES_POSTERIOR_STD if frame_code else None
        elif posterior_std is not None and not frame_code:
            raise ValueError(
                f"posterior_std={posterior_std!r} needs architecture='frames': the conv stack "
                f"{architecture!r} learns its posterior spread per input (leave posterior_std "
                "at 'auto')"
            )
        if posterior_std is not None and (
            isinstance(posterior_std, bool)
            or not isinstance(posterior_std, (int, float))
            or not 0.0 < float(posterior_std) < float("inf")
        ):
            raise ValueError(
                f"posterior_std={posterior_std!r} must be a finite number > 0 (e.g. 0.05), None "
                "for a learned one, or 'auto'"
            )
        frames = None
        if frame_code:
            # the inner dynamics of this FrameAE are never used: a minimal one
            frames = FrameAE(
                tuple(obs_shape),
                action_dim,
                position_dim=position_dim,
                circle=circle,
                velocity=velocity,
                velocity_scale=velocity_scale,
                velocity_frames=2,  # E2C's bound is written for one pair of frames
                dynamics_kwargs={"hidden": 1, "layers": 1, "reward": False},
            )
            arch, n = "frames", frames.latent_dim
            if latent_dim is not None and int(latent_dim) != n:
                raise ValueError(
                    f"latent_dim={latent_dim} must be {n} for architecture='frames' with "
                    f"position_dim={frames.position_dim}, velocity={velocity!r} (the frame code's "
                    "size): leave latent_dim unset"
                )
        else:
            if architecture not in E2C_ARCHITECTURES:
                raise ValueError(
                    f"architecture={architecture!r} is unknown: choose one of {E2C_ARCHITECTURES}"
                )
            arch = resolve_architecture(architecture, tuple(obs_shape))
            n = PRESETS[arch]["latent_dim"] if latent_dim is None else latent_dim
        preset = PRESETS[arch]
        super().__init__(obs_shape, action_dim, n)
        if transition_form not in TRANSITION_FORMS:
            raise ValueError(
                f"transition_form={transition_form!r} is unknown: choose one of {TRANSITION_FORMS}"
            )
        if jacobian not in JACOBIANS:
            raise ValueError(f"jacobian={jacobian!r} is unknown: choose one of {JACOBIANS}")
        lam = preset["lam"] if lam is None else float(lam)
        if not lam >= 0.0:
            raise ValueError(f"lam={lam} must be >= 0 (the paper uses 0.45 for the pendulum)")
        self.architecture, self.transition_form, self.jacobian = arch, transition_form, jacobian
        if frames is None:  # the conv stacks' own recipe (the class's is the frame code's)
            self.train_defaults = TRAIN_DEFAULTS["conv"]
        self.lam, self.hidden = lam, int(hidden)
        n, m = self.latent_dim, self.action_dim
        #: the frame parts of ``architecture="frames"`` (``None`` for the conv stacks)
        self.frames = frames
        if frames is None:
            self.encoder = ConvEncoder(self.obs_shape, 2 * n, arch)
            self.decoder = ConvDecoder(self.encoder, self.obs_shape, n, arch)
        else:
            log_std = torch.full((n,), -2.0 if posterior_std is None else math.log(posterior_std))
            # a fixed standard deviation is a buffer (saved, not trained)
            if posterior_std is None:
                self.log_std = nn.Parameter(log_std)
            else:
                self.register_buffer("log_std", log_std)
        self.posterior_std = None if posterior_std is None else float(posterior_std)
        self.transition_gradient = transition_gradient
        a_size = n * n if transition_form == "full" else 2 * n
        self.heads_sizes = (a_size, n * m, n)
        # starts near z' = z: A = I + small, B and o small
        self.trans = transition_mlp(n, self.hidden, sum(self.heads_sizes))

    # -- building blocks -----------------------------------------------------------------------
    def dynamics(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The transition heads at ``z``: ``A (..., n, n)``, ``B (..., n, m)``, ``o (..., n)``.

        :param z: latents ``(..., n)``
        :return: ``(A, B, o)``
        """
        n, m = self.latent_dim, self.action_dim
        a_par, b_par, o = self.trans(z).split(self.heads_sizes, dim=-1)
        eye = torch.eye(n, dtype=z.dtype, device=z.device)
        if self.transition_form == "full":
            A = eye + a_par.reshape(*z.shape[:-1], n, n)
        else:
            v, r = a_par.split(n, dim=-1)
            A = eye + v.unsqueeze(-1) * r.unsqueeze(-2)
        return A, b_par.reshape(*z.shape[:-1], n, m), o

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """Diagonal Gaussian posterior ``q(z|o)``.

        :param obs: ``(..., F, H, W)`` uint8 or float in [0, 1]
        :return: Normal with batch shape ``(..., n)``
        """
        if self.frames is not None:
            mean = self.frames.encode(obs).mean
            return torch.distributions.Normal(mean, self._frame_std(mean), validate_args=False)
        out, lead = self._encoder_out(obs)
        mean, log_var = out.chunk(2, dim=-1)
        std = torch.exp(0.5 * log_var.clamp(-20.0, 10.0))
        return torch.distributions.Normal(
            mean.reshape(*lead, -1), std.reshape(*lead, -1), validate_args=False
        )

    def _frame_std(self, like: torch.Tensor) -> torch.Tensor:
        """The frames architecture's state-independent posterior spread, shaped like ``like``."""
        return torch.exp(self.log_std.clamp(-10.0, 5.0)).expand_as(like)

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Next-latent mean ``A(z) z + B(z) a + o(z)``.

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :return: ``(..., n)``
        """
        A, B, o = self.dynamics(z)
        return (A @ z.unsqueeze(-1) + B @ a.unsqueeze(-1)).squeeze(-1) + o

    def linearize(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(A, B)`` at ``(z, a)``: the heads (``jacobian="model"``) or autograd Jacobians.

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :return: ``A (..., n, n)``, ``B (..., n, m)``
        """
        if self.jacobian == "autograd":
            return super().linearize(z, a)
        batch = torch.broadcast_shapes(z.shape[:-1], a.shape[:-1])
        A, B, _ = self.dynamics(z.expand(*batch, z.shape[-1]))
        return A, B

    # -- objective -----------------------------------------------------------------------------
    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
        """E2C's negative bound on a batch of ``obs``, ``action`` (model space), ``next_obs``.

        :param batch: mapping or TensorDict
        :return: ``(loss, info)`` with ``train/recon_bce``, ``train/pred_bce``, ``train/kl``,
            ``train/kl_transition``, ``train/model_loss`` and the encoder mean in ``_z``
        """
        x, x_next, a = self._loss_inputs(batch)
        b = x.shape[0]
        if self.frames is not None:
            # the frames' own targets (pooled, blurred), each frame encoded once
            px, px_next = self.frames.pixels(x), self.frames.pixels(x_next)
            e = self.frames._code(torch.cat([px, px_next[:, -1:]], 1))
            mu = self.frames.velocity_code(e[:, -3], e[:, -2])
            mu_next = self.frames.velocity_code(e[:, -2], e[:, -1])
            std = std_next = self._frame_std(mu)
        else:
            # one encoder pass over o_t and o_{t+1} together (fewer, larger kernels)
            q = self.encode(torch.cat([x, x_next]))
            mu, mu_next = q.loc.split(b)
            std, std_next = q.scale.split(b)
        z = mu + std * torch.randn_like(mu)
        # the transition terms' view of the encoder: its outputs, or (``"stop"``) constants
        zt, mut, stdt, mu_next, std_next = (
            (z, mu, std, mu_next, std_next)
            if self.transition_gradient == "joint"
            else tuple(t.detach() for t in (z, mu, std, mu_next, std_next))
        )
        A, B, o = self.dynamics(zt)
        Bu_o = (B @ a.unsqueeze(-1)).squeeze(-1) + o
        # the same noise pushed through A: z' = A z + B a + o  ~  N(A μ + B a + o, A Σ Aᵀ)
        z_pred = (A @ zt.unsqueeze(-1)).squeeze(-1) + Bu_o
        m_pred = (A @ mut.unsqueeze(-1)).squeeze(-1) + Bu_o

        if self.frames is not None:
            logits = self.frames.frame_logits(torch.cat([z, z_pred]))
            recon, pred = bernoulli_nll(logits[:b], px), bernoulli_nll(logits[b:], px_next)
        else:
            recon, pred = self._pixel_nll(z, z_pred, x, x_next)
        # ``"stop"``: the prior pulls the velocity half towards 0, which folds the code's angle,
        # so it too sees the encoder's mean as a constant
        kl_mu = mu if self.transition_gradient == "joint" else mut
        kl = (0.5 * (kl_mu.square() + std.square() - 1.0) - torch.log(std)).sum(-1).mean()
        kl_trans = _kl_pushforward(m_pred, A, stdt, mu_next, std_next).mean()
        total = recon + pred + kl + self.lam * kl_trans
        return total, self._loss_info(total, recon, pred, mu, kl=kl, kl_transition=kl_trans)

    def config(self) -> dict[str, Any]:
        """Constructor arguments as JSON-serialisable values."""
        return {
            **super().config(),
            "architecture": self.architecture,
            "transition_form": self.transition_form,
            "jacobian": self.jacobian,
            "lam": self.lam,
            "hidden": self.hidden,
            # resolved values, so that a file means the same model whatever the defaults become
            **(
                {k: getattr(self.frames, k) for k in FRAME_CODE_KEYS}
                | {"posterior_std": self.posterior_std}
                if self.frames is not None
                else {}
            ),
            "transition_gradient": self.transition_gradient,
        }

    # -- the frames architecture ---------------------------------------------------------------
    @classmethod
    def task_defaults(cls, task: Any) -> dict[str, Any]:
        """The frame code's layout for the task's configuration space
        (:func:`~ccmbrl.models.frame_ae.frame_layout`), used by ``architecture="frames"`` only.

        :param task: the env's :class:`ccmbrl.tasks.Task` or ``None``
        :return: keyword arguments
        """
        if task is None:
            return {}
        layout = frame_layout(getattr(task, "configuration", ()))
        return {k: v for k, v in layout.items() if k in FRAME_LAYOUT_KEYS}

    @classmethod
    def merge_task_defaults(
        cls, defaults: dict[str, Any], kwargs: dict[str, Any]
    ) -> dict[str, Any]:
        """The task's frame layout for ``architecture="frames"`` (a caller who sets
        ``position_dim`` replaces the whole layout), nothing of it for the conv stacks.

        :param defaults: :meth:`task_defaults` of the env's task
        :param kwargs: the caller's arguments
        :return: the merged arguments
        """
        if kwargs.get("architecture", DEFAULT_ARCHITECTURE) != "frames" or "position_dim" in kwargs:
            defaults = {k: v for k, v in defaults.items() if k not in FRAME_LAYOUT_KEYS}
        return {**defaults, **kwargs}

    def prepare(self, data: Mapping[str, torch.Tensor]) -> None:
        """Set the frame parts' mean frame from the data (``"frames"``; the conv stacks need
        nothing).

        :param data: the dataset's tensors
        """
        if self.frames is not None:
            self.frames.prepare(data)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Position codes ``(..., k)`` of single frames (``architecture="frames"`` only).

        :param frames: frames ``(..., H, W)``
        :return: codes
        """
        if self.frames is None:
            raise TypeError(
                f"architecture={self.architecture!r} encodes frame pairs, not single frames: "
                "encode_frames needs architecture='frames'"
            )
        return self.frames.encode_frames(frames)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Pixel probabilities in [0, 1] for latents ``(..., n)``.

        :param z: latents
        :return: ``(..., F, H, W)``
        """
        if self.frames is not None:
            return self.frames.decode(z)
        return super().decode(z)


def _kl_pushforward(
    m1: torch.Tensor, A: torch.Tensor, std: torch.Tensor, m2: torch.Tensor, std2: torch.Tensor
) -> torch.Tensor:
    """``KL(N(m1, A diag(std²) Aᵀ) ‖ N(m2, diag(std2²)))`` per row, in closed form."""
    var2 = std2.square()
    trace = (A.square() * std.square().unsqueeze(-2)).sum(-1).div(var2).sum(-1)
    maha = (m2 - m1).square().div(var2).sum(-1)
    # ln det(A Σ Aᵀ) = ln det(A)² + Σ ln σ²; the floor keeps a (rare) singular A finite
    logdet1 = torch.log(torch.linalg.det(A).square() + 1e-8) + 2.0 * torch.log(std).sum(-1)
    logdet2 = torch.log(var2).sum(-1)
    return 0.5 * (trace + maha - m1.shape[-1] + logdet2 - logdet1)
