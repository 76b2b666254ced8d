"""Convolutional encoders and decoders shared by the world models (the paper's appendix presets)."""

from __future__ import annotations

import math

import torch
from torch import nn

#: Use channels_last memory format in the conv stacks: oneDNN's faster kernels on CPU (measured in
#: benchmarks/bench_training.py, which also times the contiguous format by switching this off).
CHANNELS_LAST = True

_FORMAT = lambda: torch.channels_last if CHANNELS_LAST else torch.contiguous_format  # noqa: E731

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
        self.to(memory_format=_FORMAT())  # see CHANNELS_LAST

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """:param x: ``(B, F, H, W)`` floats; :return: ``(B, out_dim)``"""
        return self.net(x.contiguous(memory_format=_FORMAT()))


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
        self.to(memory_format=_FORMAT())  # see CHANNELS_LAST

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """:param z: ``(B, n)``; :return: logits ``(B, F, H, W)``"""
        x = self.fc(z).reshape(z.shape[0], *self.feature_shape)
        return self.net(x.contiguous(memory_format=_FORMAT())).contiguous()
