"""A deterministic autoencoder with a residual MLP transition: the second, pluggable world model."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from ccmbrl.models.base import register_model
from ccmbrl.models.e2c import PRESETS
from ccmbrl.models.nets import (
    ConvDecoder,
    ConvEncoder,
    ConvWorldModel,
    resolve_architecture,
    transition_mlp,
)


@register_model
class AE(ConvWorldModel):
    """Deterministic autoencoder with ``z' = z + g([z, a])`` (g an MLP), no explicit A/B heads.

    It relies on :class:`WorldModel`'s default autograd :meth:`linearize`. Loss: Bernoulli
    cross-entropy of the reconstruction and of the decoded prediction, plus ``latent_weight`` times
    the squared error between the predicted and the encoded next latent, plus a small L2 penalty
    on the latents (a deterministic code has no KL to keep its scale in check).

    :param obs_shape: ``(frames, H, W)``
    :param action_dim: model-side action size ``m``
    :param latent_dim: latent size ``n`` (default: the architecture's preset)
    :param architecture: as for :class:`~ccmbrl.models.E2C`
    :param hidden: width of the transition MLP's hidden layers
    :param latent_weight: weight of the latent prediction error
    :param latent_l2: weight of the latent L2 penalty
    :param encoder_std: fixed scale of the (point-mass-like) Normal returned by :meth:`encode`
    """

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        latent_dim: int | None = None,
        *,
        architecture: str = "auto",
        hidden: int = 100,
        latent_weight: float = 1.0,
        latent_l2: float = 1e-3,
        encoder_std: float = 1e-3,
    ) -> None:
        arch = resolve_architecture(architecture, tuple(obs_shape))
        n_default = PRESETS[arch]["latent_dim"]
        super().__init__(obs_shape, action_dim, n_default if latent_dim is None else latent_dim)
        for name, value in (("latent_weight", latent_weight), ("latent_l2", latent_l2)):
            if not float(value) >= 0.0:
                raise ValueError(f"{name}={value} must be >= 0")
        if not float(encoder_std) > 0.0:
            raise ValueError(f"encoder_std={encoder_std} must be > 0 (a small scale such as 1e-3)")
        self.architecture, self.hidden = arch, int(hidden)
        self.latent_weight, self.latent_l2 = float(latent_weight), float(latent_l2)
        self.encoder_std = float(encoder_std)
        n, m = self.latent_dim, self.action_dim
        self.encoder = ConvEncoder(self.obs_shape, n, arch)
        self.decoder = ConvDecoder(self.encoder, self.obs_shape, n, arch)
        self.trans = transition_mlp(n + m, self.hidden, n)  # starts near the identity map

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """A Normal centred on the deterministic code with a fixed tiny scale.

        :param obs: ``(..., F, H, W)`` uint8 or float in [0, 1]
        :return: Normal with batch shape ``(..., n)``
        """
        out, lead = self._encoder_out(obs)
        z = out.reshape(*lead, self.latent_dim)
        return torch.distributions.Normal(
            z, torch.full_like(z, self.encoder_std), validate_args=False
        )

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Residual step ``z + g([z, a])``.

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :return: ``(..., n)``
        """
        batch = torch.broadcast_shapes(z.shape[:-1], a.shape[:-1])
        z = z.expand(*batch, z.shape[-1])
        return z + self.trans(torch.cat([z, a.expand(*batch, a.shape[-1]).to(z.dtype)], dim=-1))

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
        """Reconstruction + prediction cross-entropy + latent prediction error + latent L2.

        :param batch: mapping or TensorDict with ``obs``, ``action`` (model space), ``next_obs``
        :return: ``(loss, info)`` with ``train/recon_bce``, ``train/pred_bce``,
            ``train/latent_mse``, ``train/latent_l2``, ``train/model_loss`` and ``_z``
        """
        x, x_next, a = self._loss_inputs(batch)
        z, z_next = self.encode(torch.cat([x, x_next])).loc.split(x.shape[0])
        z_pred = self.transition(z, a)
        recon, pred = self._pixel_nll(z, z_pred, x, x_next)
        latent_mse = (z_pred - z_next).square().sum(-1).mean()
        l2 = z.square().sum(-1).mean()
        total = recon + pred + self.latent_weight * latent_mse + self.latent_l2 * l2
        return total, self._loss_info(total, recon, pred, z, latent_mse=latent_mse, latent_l2=l2)

    def config(self) -> dict[str, Any]:
        """Constructor arguments as JSON-serialisable values."""
        return {
            **super().config(),
            "architecture": self.architecture,
            "hidden": self.hidden,
            "latent_weight": self.latent_weight,
            "latent_l2": self.latent_l2,
            "encoder_std": self.encoder_std,
        }
