"""Convolutional encoders and decoders shared by the world models (the paper's appendix presets).

Also the plumbing E2C and AE share: :class:`ConvWorldModel` (decoding, the batch inputs of a loss,
its two pixel cross-entropy terms), :func:`transition_mlp` and :func:`bernoulli_nll`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ccmbrl.models.base import WorldModel

#: Memory format of the conv stacks: channels_last runs oneDNN's faster kernels on CPU (measured in
#: benchmarks/bench_training.py, which times the contiguous format through set_memory_format).
MEMORY_FORMAT = torch.channels_last

#: Architecture names accepted by the models; ``"auto"`` picks one from the observation shape.
ARCHITECTURES = ("auto", "pendulum", "cartpole", "generic")


def resolve_architecture(architecture: str, obs_shape: tuple[int, ...]) -> str:
    """The concrete architecture for ``obs_shape``: pendulum for 48×48, cart-pole for 80×80.

    :param architecture: one of :data:`ARCHITECTURES`
    :param obs_shape: ``(frames, H, W)``
    :return: ``"pendulum"``, ``"cartpole"`` or ``"generic"``
    """
    if architecture not in ARCHITECTURES:
        raise ValueError(f"architecture={architecture!r} is unknown: choose one of {ARCHITECTURES}")
    hw = tuple(obs_shape[1:])
    if architecture == "auto":
        return {(48, 48): "pendulum", (80, 80): "cartpole"}.get(hw, "generic")
    if architecture == "cartpole" and (hw[0] % 8 or hw[1] % 8):
        raise ValueError(
            f"the cartpole architecture needs H and W divisible by 8, got {hw}: "
            "use architecture='generic'"
        )
    return architecture


def _halvings(obs_shape: tuple[int, ...], architecture: str) -> tuple[int, ...]:
    """Conv channels of the stride-2 encoder: two layers for the pendulum, more for large images."""
    if architecture == "pendulum":
        return (16, 32)
    # generic: halve (ceil) until the feature map is at most 12 pixels on its longest side
    size, layers = max(obs_shape[1:]), 0
    while size > 12 and layers < 5:
        size, layers = math.ceil(size / 2), layers + 1
    return (32,) * max(layers, 1)


class ConvEncoder(nn.Module):
    """Pixels ``(B, F, H, W)`` in [0, 1] -> features ``(B, out_dim)``.

    :param obs_shape: ``(frames, H, W)``
    :param out_dim: output size (``2n`` for a Gaussian encoder)
    :param architecture: ``"pendulum"``, ``"cartpole"`` or ``"generic"`` (already resolved)
    """

    def __init__(self, obs_shape: tuple[int, ...], out_dim: int, architecture: str) -> None:
        super().__init__()
        frames, h, w = obs_shape
        layers: list[nn.Module] = []
        if architecture == "cartpole":
            # 32×5×5 s1 → 32×5×5 s2 → 32×5×5 s2 → 10×5×5 s2 → 200 → out
            chans, strides, hidden = (32, 32, 32, 10), (1, 2, 2, 2), 200
            kernel, pad = 5, 2
        else:
            chans = _halvings(obs_shape, architecture)
            strides, hidden, kernel, pad = (2,) * len(chans), 256, 3, 1
        c_in = frames
        self.sizes = [(h, w)]  # spatial size before each layer, for the decoder to invert
        for c, s in zip(chans, strides):
            layers += [nn.Conv2d(c_in, c, kernel, stride=s, padding=pad), nn.ReLU()]
            h, w = (h + 2 * pad - kernel) // s + 1, (w + 2 * pad - kernel) // s + 1
            self.sizes.append((h, w))
            c_in = c
        self.feature_shape = (c_in, h, w)
        self.net = nn.Sequential(
            *layers,
            nn.Flatten(),
            nn.Linear(c_in * h * w, hidden),
            nn.ReLU(),
            nn.Linear(hidden, out_dim),
        )
        self.memory_format = MEMORY_FORMAT
        self.to(memory_format=self.memory_format)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """:param x: ``(B, F, H, W)`` floats; :return: ``(B, out_dim)``"""
        return self.net(x.contiguous(memory_format=self.memory_format))


class ConvDecoder(nn.Module):
    """Latents ``(B, n)`` -> pixel logits ``(B, F, H, W)``, mirroring a :class:`ConvEncoder`.

    :param encoder: the encoder to mirror (sizes and channels)
    :param obs_shape: ``(frames, H, W)``
    :param latent_dim: ``n``
    :param architecture: ``"pendulum"``, ``"cartpole"`` or ``"generic"`` (already resolved)
    """

    def __init__(
        self, encoder: ConvEncoder, obs_shape: tuple[int, ...], latent_dim: int, architecture: str
    ) -> None:
        super().__init__()
        frames = obs_shape[0]
        c, h, w = encoder.feature_shape
        self.feature_shape = (c, h, w)
        layers: list[nn.Module] = []
        if architecture == "cartpole":
            # 200 → 1000 → 3 × (upsample ×2, convT 32×5×5) → convT 2×5×5
            hidden, c_in = 200, c
            for _ in range(3):
                layers += [
                    nn.Upsample(scale_factor=2),
                    nn.ConvTranspose2d(c_in, 32, 5, padding=2),
                    nn.ReLU(),
                ]
                c_in = 32
            layers.append(nn.ConvTranspose2d(c_in, frames, 5, padding=2))
        else:
            # 256 → C·h·w → stride-2 transposed convs back through the encoder's sizes
            hidden = 256
            chans = [m.in_channels for m in encoder.net if isinstance(m, nn.Conv2d)]
            outs = list(reversed(chans[1:])) + [frames]
            ins = [c, *outs[:-1]]
            sizes = list(reversed(encoder.sizes))
            for i, (ci, co) in enumerate(zip(ins, outs)):
                (hi, wi), (ho, wo) = sizes[i], sizes[i + 1]
                pad_h, pad_w = ho - (2 * hi - 1), wo - (2 * wi - 1)
                layers.append(
                    nn.ConvTranspose2d(
                        ci, co, 3, stride=2, padding=1, output_padding=(pad_h, pad_w)
                    )
                )
                if i < len(ins) - 1:
                    layers.append(nn.ReLU())
        self.fc = nn.Sequential(
            nn.Linear(latent_dim, hidden), nn.ReLU(), nn.Linear(hidden, c * h * w), nn.ReLU()
        )
        self.net = nn.Sequential(*layers)
        self.memory_format = MEMORY_FORMAT
        self.to(memory_format=self.memory_format)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """:param z: ``(B, n)``; :return: logits ``(B, F, H, W)``"""
        x = self.fc(z).reshape(z.shape[0], *self.feature_shape)
        return self.net(x.contiguous(memory_format=self.memory_format)).contiguous()


def set_memory_format(model: nn.Module, memory_format: torch.memory_format) -> nn.Module:
    """Put every conv stack of ``model`` (weights and the inputs they take) in ``memory_format``.

    :param model: a model with :class:`ConvEncoder` / :class:`ConvDecoder` submodules
    :param memory_format: e.g. ``torch.contiguous_format`` (the default is :data:`MEMORY_FORMAT`)
    :return: the model
    """
    for module in model.modules():
        if isinstance(module, (ConvEncoder, ConvDecoder)):
            module.memory_format = memory_format
            module.to(memory_format=memory_format)
    return model


def bernoulli_nll(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Bernoulli cross-entropy summed over pixels, averaged over the batch.

    :param logits: decoder logits ``(B, F, H, W)``
    :param target: pixel intensities in [0, 1], same shape
    :return: scalar
    """
    return F.binary_cross_entropy_with_logits(logits, target, reduction="sum") / logits.shape[0]


def transition_mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Two ELU hidden layers, the last layer scaled down so the model starts near ``z' = z``.

    ELU keeps the transition and its Jacobians smooth in ``z`` (planners linearise them).

    :param in_dim: input size
    :param hidden: width of both hidden layers
    :param out_dim: output size
    :return: the MLP
    """
    mlp = nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.ELU(),
        nn.Linear(hidden, hidden),
        nn.ELU(),
        nn.Linear(hidden, out_dim),
    )
    with torch.no_grad():
        mlp[-1].weight.mul_(0.1)
        mlp[-1].bias.zero_()
    return mlp


class ConvWorldModel(WorldModel):
    """A :class:`~ccmbrl.models.WorldModel` with a :class:`ConvEncoder` ``encoder`` and a
    :class:`ConvDecoder` ``decoder``: the decoding and loss plumbing E2C and AE share.

    Subclasses build ``self.encoder`` and ``self.decoder`` and implement :meth:`encode`,
    :meth:`transition` and :meth:`loss` (with the helpers below).
    """

    def _encoder_out(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        """Encoder output ``(B, out_dim)`` for observations ``(..., F, H, W)``, and the ``...``."""
        x = self.preprocess(obs)
        return self.encoder(x.reshape(-1, *self.obs_shape)), x.shape[:-3]

    def decode_logits(self, z: torch.Tensor) -> torch.Tensor:
        """Pixel logits ``(..., F, H, W)`` for latents ``(..., n)``."""
        out = self.decoder(z.reshape(-1, self.latent_dim))
        return out.reshape(*z.shape[:-1], *self.obs_shape)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Pixel probabilities in [0, 1] for latents ``(..., n)``.

        :param z: latents
        :return: ``(..., F, H, W)``
        """
        return torch.sigmoid(self.decode_logits(z))

    def _loss_inputs(
        self, batch: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``obs`` and ``next_obs`` as floats in [0, 1], ``action`` as a tensor like them."""
        x = self.preprocess(batch["obs"])
        x_next = self.preprocess(batch["next_obs"])
        a = torch.as_tensor(batch["action"], dtype=x.dtype, device=x.device)
        return x, x_next, a

    def _pixel_nll(
        self, z: torch.Tensor, z_pred: torch.Tensor, x: torch.Tensor, x_next: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-entropies of ``x`` decoded from ``z`` and of ``x_next`` from ``z_pred``.

        One decoder pass over both (fewer, larger kernels).
        """
        b = z.shape[0]
        logits = self.decode_logits(torch.cat([z, z_pred]))
        return bernoulli_nll(logits[:b], x), bernoulli_nll(logits[b:], x_next)

    @staticmethod
    def _loss_info(
        total: torch.Tensor,
        recon: torch.Tensor,
        pred: torch.Tensor,
        z: torch.Tensor,
        **terms: torch.Tensor,
    ) -> dict[str, Any]:
        """``loss``'s info: ``train/recon_bce``, ``train/pred_bce``, ``train/<term>``…,
        ``train/model_loss`` as floats, and the latents ``z`` (in the graph) as ``_z``."""
        return {
            "train/recon_bce": recon.item(),
            "train/pred_bce": pred.item(),
            **{f"train/{name}": value.item() for name, value in terms.items()},
            "train/model_loss": total.item(),
            "_z": z,
        }
