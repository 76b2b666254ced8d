"""FrameAE: a pixel world model whose latent holds position *and* velocity by construction.

Each frame is encoded on its own (a shared per-frame encoder ``e``); the latent of an observation
``[x_{t-1}, x_t]`` is ``z = [e(x_t), s · (e(x_t) − e(x_{t-1}))]``: the position code and its
frame difference — or, for a code on the unit circle (``velocity="angle"``), the position and the
signed angle turned between the frames, ``z = [e(x_t), s · ∠(e(x_{t-1}), e(x_t))]``. A decoder
reconstructs every frame from its own code, so ``e`` is trained by reconstruction alone; the
velocity half needs no learning at all. Dynamics, reward and termination are an inner
:class:`~ccmbrl.models.MLP` on these latents, trained on detached codes (the decoupled recipe:
the encoder never bends to make the dynamics easy, and the inner model can be refitted on cached
latents in seconds with :meth:`FrameAE.fit_dynamics`, e.g. for a β sweep).

Why (measured, docs/why-control.md): E2C's and a two-frame autoencoder's latents do not hold the
pendulum's velocity (probe R² θ̇ 0.08 / 0.004), and nothing plans without it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ccmbrl.models.base import Stage, WorldModel, register_model
from ccmbrl.models.mlp import MLP, mlp


class SpatialSoftmaxEncoder(nn.Module):
    """Conv features → a softmax over pixels per channel → expected ``(x, y)`` per channel
    ("keypoints", Finn et al. 2016, deep spatial autoencoders) → a linear map to the code.

    Keypoints move linearly with the objects in the frame, so a rotating rod's tip gives
    ``(sin θ, cos θ)`` directly: far easier to learn than an MLP on raw pixels (measured,
    docs/why-control.md).

    :param frame_shape: ``(h, w)`` of the (pooled) frames
    :param out: code size
    :param temperature: initial softmax temperature (learned; a sharp start keeps the keypoints
        from sitting at the image centre)
    :param keypoints: number of conv channels / keypoints
    """

    def __init__(
        self, frame_shape: tuple[int, int], out: int, temperature: float = 10.0, keypoints: int = 8
    ) -> None:
        super().__init__()
        h, w = frame_shape
        self.frame_shape = (h, w)
        self.conv = nn.Sequential(
            nn.Conv2d(1, 16, 5, padding=2),
            nn.ReLU(),
            nn.Conv2d(16, keypoints, 5, padding=2),
        )
        self.log_temperature = nn.Parameter(torch.tensor(float(temperature)).log())
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], -1))  # (P, 2)
        self.head = nn.Linear(2 * keypoints, out)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """Codes ``(..., out)`` of flattened frames ``(..., h·w)``.

        :param pixels: pooled, flattened, mean-subtracted frames
        :return: codes
        """
        lead = pixels.shape[:-1]
        x = pixels.reshape(-1, 1, *self.frame_shape)
        feat = self.conv(x).flatten(2) * self.log_temperature.exp()  # (B, K, P)
        points = torch.softmax(feat, -1) @ self.grid  # (B, K, 2) expected coordinates
        return self.head(points.flatten(1)).reshape(*lead, -1)


@register_model
class FrameAE(WorldModel):
    """Per-frame autoencoder with a frame-difference velocity and an MLP latent dynamics model.

    :param obs_shape: ``(frames, H, W)`` with ``frames >= 2``
    :param action_dim: model-side action size ``m``
    :param latent_dim: ``2 · position_dim``, or ``3`` with ``velocity="angle"`` (derived;
        accepted for a uniform interface)
    :param position_dim: size ``k`` of the per-frame position code (default 4: a flat code with
        room for two moving parts, the layout for an env whose geometry is not known)
    :param circle: project the position code onto the unit circle (``position_dim == 2``): the
        configuration space of a pendulum-like rotor is S¹, so a flat code must fold or tear it.
        Off by default: it is a fact of an env with one rotor, set by its task
        (``Task.pixel_model_kwargs``); a position on a circle cannot hold a translation
    :param velocity: how the latent holds the velocity: ``"difference"`` (the ``k``-vector
        ``e(x_t) − e(x_{t-1})``) or ``"angle"`` (``circle=True`` only: the one signed angle
        between the two codes on the circle, i.e. the rotor's angular velocity — the state's own
        coordinates; a chord vector instead turns with the angle, so the dynamics must learn that
        rotation from data)
    :param velocity_scale: ``s``, scale of the velocity in the latent
    :param hidden: width of the encoder's and decoder's hidden layers
    :param blur: standard deviation (in pooled pixels) of a Gaussian blur applied to every frame
        before it is encoded and as the reconstruction target: a thin rod's pixels barely overlap
        between nearby angles, so an unblurred pixel loss gives almost no gradient towards the
        right angle; blurring widens that basin
    :param encoder: ``"keypoints"`` (:class:`SpatialSoftmaxEncoder`) or ``"mlp"`` (an MLP on
        the pixels)
    :param downsample: average-pool each frame by this factor before encoding, and reconstruct
        the pooled frame (2: 48×48 → 24×24, 4× less compute; the rod is still several pixels)
    :param dynamics_kwargs: keyword arguments of the inner :class:`~ccmbrl.models.MLP`
        (``hidden``, ``layers``, ``ensemble``, ``termination``, ...), over
        :attr:`dynamics_defaults`
    :param keypoint_temperature: initial softmax temperature of the keypoint encoder
    """

    #: The recipe of :func:`ccmbrl.recipes.train_model`: 15 epochs of the autoencoder, then 60
    #: epochs of the inner dynamics on the frozen latents (measured on the pendulum swing-up,
    #: docs/why-control.md).
    #: The agent's refits continue the trained model on the grown replay buffer: 15 passes of the
    #: autoencoder — what every online result in docs/why-control.md §6 ran with (the agent
    #: fills ``n_epochs`` from the first fit's ``epochs``; 3 passes learned worse, see
    #: docs/agent.md) — and 100 of the cheap latent dynamics (measured online: 20 left the
    #: swing-up at 0.008 time-in-goal and a return of −805, 100 gave 0.240 and −521).
    train_defaults = MappingProxyType(
        {  # read-only: a script cannot change it for every caller
            "epochs": 15,
            "batch_size": 128,
            "lr": 1e-3,
            "dynamics_epochs": 60,
            "dynamics_batch_size": 256,
            "dynamics_lr": 1e-3,
            "refit_epochs": 15,
            "refit_dynamics_epochs": 100,
        }
    )

    #: The inner dynamics' defaults (measured on two encoders, docs/why-control.md): ReLU plans
    #: better on keypoint codes than SiLU (swing-up 0.55 → 0.64 and 0.36 → 0.52) and is cheaper;
    #: a 64-wide reward head costs nothing in time-in-goal and a quarter of the head's time.
    dynamics_defaults: dict[str, Any] = {"activation": "relu", "head_hidden": 64}

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        latent_dim: int | None = None,
        *,
        position_dim: int = 4,
        circle: bool = False,
        velocity: str = "difference",
        velocity_scale: float = 4.0,
        hidden: int = 256,
        blur: float = 1.5,
        encoder: str = "keypoints",
        downsample: int = 2,
        dynamics_kwargs: dict[str, Any] | None = None,
        keypoint_temperature: float = 10.0,
    ) -> None:
        obs_shape = tuple(int(s) for s in obs_shape)
        if len(obs_shape) != 3 or obs_shape[0] < 2:
            raise ValueError(
                f"obs_shape={obs_shape} must be (frames >= 2, H, W): FrameAE reads the velocity "
                "from the last two frames (use a ccmbrl pixel env with frames=2)"
            )
        k = int(position_dim)
        if k < 1:
            raise ValueError(f"position_dim={position_dim!r} must be a positive integer")
        if circle and k != 2:
            raise ValueError(f"circle=True needs position_dim=2 (got {k}): or pass circle=False")
        if velocity not in ("difference", "angle"):
            raise ValueError(f"velocity={velocity!r} is unknown: use 'difference' or 'angle'")
        if velocity == "angle" and not circle:
            raise ValueError(
                "velocity='angle' needs circle=True (an angle between codes on the unit circle): "
                "or pass velocity='difference'"
            )
        n = k + (1 if velocity == "angle" else k)
        if latent_dim is not None and int(latent_dim) != n:
            what = "position_dim + 1" if velocity == "angle" else "2 · position_dim"
            raise ValueError(f"latent_dim={latent_dim} must be {what} = {n}")
        super().__init__(obs_shape, action_dim, n)
        self.velocity = velocity
        if not float(velocity_scale) > 0:
            raise ValueError(f"velocity_scale={velocity_scale!r} must be > 0")
        self.position_dim, self.circle = k, bool(circle)
        self.velocity_scale, self.hidden = float(velocity_scale), int(hidden)
        # stored merged, so a saved model rebuilds the same inner network if the defaults move
        self.dynamics_kwargs = {**self.dynamics_defaults, **(dynamics_kwargs or {})}
        self.keypoint_temperature = float(keypoint_temperature)
        self.downsample = int(downsample)
        if self.downsample < 1 or obs_shape[1] % self.downsample or obs_shape[2] % self.downsample:
            raise ValueError(
                f"downsample={downsample!r} must be a positive integer dividing the frame size "
                f"{obs_shape[1:]}"
            )
        self.frame_shape = (obs_shape[1] // self.downsample, obs_shape[2] // self.downsample)
        self.blur = float(blur)
        if not self.blur >= 0:
            raise ValueError(f"blur={blur!r} must be >= 0 (0: no blur)")
        radius = max(1, int(math.ceil(3 * self.blur)))
        taps = torch.exp(-0.5 * (torch.arange(-radius, radius + 1) / max(self.blur, 1e-6)) ** 2)
        self.register_buffer("blur_taps", taps / taps.sum())
        pixels = self.frame_shape[0] * self.frame_shape[1]
        # The mean frame (set from the data by prepare): the encoder sees the deviation from it and
        # the decoder predicts logits around it, so training starts past the mean-image plateau.
        self.register_buffer("mean_frame", torch.full((pixels,), 0.5))
        if encoder not in ("keypoints", "mlp"):
            raise ValueError(f"encoder={encoder!r} is unknown: use 'keypoints' or 'mlp'")
        self.encoder_kind = encoder
        if encoder == "keypoints":
            self.encoder = SpatialSoftmaxEncoder(self.frame_shape, k, self.keypoint_temperature)
        else:
            self.encoder = mlp([pixels, self.hidden, self.hidden, k], "relu")
        self.decoder = mlp([k, self.hidden, self.hidden, pixels], "relu")
        self.dynamics = MLP((n,), action_dim, **self.dynamics_kwargs)

    @property
    def has_reward(self) -> bool:  # type: ignore[override]
        """Whether the inner dynamics model has a reward head."""
        return self.dynamics.has_reward

    @classmethod
    def task_defaults(cls, task: Any) -> dict[str, Any]:
        """The task's latent layout (``pixel_model_kwargs``) and a termination head for envs that
        terminate.

        :param task: the env's :class:`ccmbrl.tasks.Task` or ``None``
        :return: keyword arguments
        """
        if task is None:
            return {}
        return {
            **task.pixel_model_kwargs,
            "dynamics_kwargs": {"termination": bool(task.terminates)},
        }

    def recipe_stages(self, *, refit: bool = False) -> list[Stage]:
        """The decoupled recipe: ``"model"`` (the autoencoder and its dynamics, without the loss
        plugins), then ``"dynamics"`` (:meth:`fit_dynamics` on the frozen codes, where the
        plugins — e.g. the controllability regulariser — apply), with :attr:`train_defaults`.

        :param refit: a refit of a trained model: ``refit_epochs`` / ``refit_dynamics_epochs``
        :return: the two stages
        """
        r = self.train_defaults
        return [
            Stage(
                "model",
                r["refit_epochs"] if refit else r["epochs"],
                r["batch_size"],
                r["lr"],
                plugins=False,
            ),
            Stage(
                "dynamics",
                r["refit_dynamics_epochs"] if refit else r["dynamics_epochs"],
                r["dynamics_batch_size"],
                r["dynamics_lr"],
                fit_kwargs=False,
                method="fit_dynamics",
            ),
        ]

    def config(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments."""
        return {
            **super().config(),
            "position_dim": self.position_dim,
            "circle": self.circle,
            "velocity": self.velocity,
            "velocity_scale": self.velocity_scale,
            "hidden": self.hidden,
            "blur": self.blur,
            "encoder": self.encoder_kind,
            "downsample": self.downsample,
            "dynamics_kwargs": self.dynamics_kwargs,
            "keypoint_temperature": self.keypoint_temperature,
        }

    # -- codes ---------------------------------------------------------------------------------
    def _pixels(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames ``(..., H, W)`` (uint8 or [0, 1]) as pooled, flattened floats ``(..., P)``."""
        x = frames.to(self.device)
        x = x.float().div(255.0) if x.dtype == torch.uint8 else x.float()
        if self.downsample > 1:
            lead = x.shape[:-2]
            x = nn.functional.avg_pool2d(x.reshape(-1, 1, *x.shape[-2:]), self.downsample)
            x = x.reshape(*lead, *self.frame_shape)
        if self.blur > 0:  # separable Gaussian; replicate padding keeps the white border white
            lead = x.shape[:-2]
            k, r = self.blur_taps, (len(self.blur_taps) - 1) // 2
            y = nn.functional.pad(x.reshape(-1, 1, *x.shape[-2:]), (r, r, r, r), mode="replicate")
            y = nn.functional.conv2d(y, k.view(1, 1, 1, -1))
            y = nn.functional.conv2d(y, k.view(1, 1, -1, 1))
            x = y.reshape(*lead, *self.frame_shape)
        return x.flatten(-2)

    def _code(self, pixels: torch.Tensor) -> torch.Tensor:
        e = self.encoder(pixels - self.mean_frame)
        if self.circle:
            e = e / e.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        return e

    def _frame_logits(self, e: torch.Tensor) -> torch.Tensor:
        mean = self.mean_frame.clamp(1e-3, 1 - 1e-3)
        return self.decoder(e) + torch.log(mean / (1 - mean))

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Position codes ``(..., k)`` of single frames ``(..., H, W)`` (uint8 or [0, 1] floats).

        :param frames: frames
        :return: codes
        """
        return self._code(self._pixels(frames))

    def _latent(self, e_prev: torch.Tensor, e_now: torch.Tensor) -> torch.Tensor:
        if self.velocity == "angle":  # signed angle from e_prev to e_now on the unit circle
            cross = e_prev[..., 0] * e_now[..., 1] - e_prev[..., 1] * e_now[..., 0]
            turn = torch.atan2(cross, (e_prev * e_now).sum(-1)).unsqueeze(-1)
            return torch.cat([e_now, self.velocity_scale * turn], -1)
        return torch.cat([e_now, self.velocity_scale * (e_now - e_prev)], -1)

    def _earlier_code(self, e_now: torch.Tensor, vel: torch.Tensor, steps: int) -> torch.Tensor:
        """The position code ``steps`` frames before ``e_now`` at the (unscaled) velocity."""
        if self.velocity == "angle":
            c, s = torch.cos(steps * vel[..., 0]), torch.sin(steps * vel[..., 0])
            x, y = e_now[..., 0], e_now[..., 1]  # rotate back by steps · angle
            return torch.stack([c * x + s * y, c * y - s * x], -1)
        return e_now - steps * vel

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """A point mass at ``[e(x_t), s · (e(x_t) − e(x_{t-1}))]`` (or the angle form).

        :param obs: observations ``(..., F, H, W)``, uint8 or float in [0, 1]
        :return: Normal with batch shape ``(..., latent_dim)``
        """
        x = self.preprocess(obs)
        e = self.encode_frames(x[..., -2:, :, :])
        z = self._latent(e[..., 0, :], e[..., 1, :])
        return torch.distributions.Normal(z, torch.full_like(z, 1e-6), validate_args=False)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Pixel probabilities of the frames ``(..., F, H, W)``: the current frame from the
        position code, the earlier ones from the position moved back by the velocity (decoded at
        the pooled resolution, upsampled bilinearly).

        :param z: latents ``(..., latent_dim)``
        :return: probabilities
        """
        k, F = self.position_dim, self.obs_shape[0]
        e_now, vel = z[..., :k], z[..., k:] / self.velocity_scale
        codes = torch.stack([self._earlier_code(e_now, vel, F - 1 - i) for i in range(F)], -2)
        probs = torch.sigmoid(self._frame_logits(codes)).reshape(-1, F, *self.frame_shape)
        if self.downsample > 1:
            probs = nn.functional.interpolate(
                probs, size=self.obs_shape[1:], mode="bilinear", align_corners=False
            )
        return probs.reshape(*z.shape[:-1], *self.obs_shape)

    # -- dynamics (the inner model) ------------------------------------------------------------
    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Next latent mean from the inner MLP.

        :param z: latents ``(..., 2k)``
        :param a: model-space actions ``(..., m)``
        :return: next latents
        """
        return self.dynamics.transition(z, a)

    def reward(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Predicted reward (inner model's head).

        :param z: latents
        :param a: model-space actions
        :param z_next: next latents
        :return: rewards ``(...)``
        """
        return self.dynamics.reward(z, a, z_next)

    def continuation(
        self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor
    ) -> torch.Tensor | None:
        """Predicted continuation probability (inner model's head), or ``None``.

        :param z: latents
        :param a: model-space actions
        :param z_next: next latents
        :return: probabilities ``(...)`` or ``None``
        """
        return self.dynamics.continuation(z, a, z_next)

    def linearize(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The inner model's autograd Jacobians (``A``, ``B``).

        :param z: latents
        :param a: model-space actions
        :return: ``(A, B)``
        """
        return self.dynamics.linearize(z, a)

    # -- training ------------------------------------------------------------------------------
    def _latent_data(self, data: Mapping[str, torch.Tensor], rows: Any = None) -> dict:
        """Latent transitions ``(z, a, z')`` (detached) for the inner model."""
        obs, nxt = data["obs"], data["next_obs"]
        if rows is not None:
            obs, nxt = obs[rows], nxt[rows]
        with torch.no_grad():
            e = self.encode_frames(torch.cat([obs[:, -2:], nxt[:, -1:]], 1))
        out = {
            "obs": self._latent(e[:, 0], e[:, 1]),
            "next_obs": self._latent(e[:, 1], e[:, 2]),
            "action": data["action"] if rows is None else data["action"][rows],
        }
        for key in ("reward", "terminated"):
            if data.get(key) is not None:
                out[key] = data[key] if rows is None else data[key][rows]
        return out

    def prepare(self, data: Mapping[str, torch.Tensor]) -> None:
        """Set the mean frame from (a subsample of) the data.

        :param data: the dataset's tensors
        """
        n = len(data["obs"])
        rows = torch.linspace(0, n - 1, min(n, 4096)).long()
        self.mean_frame.copy_(self._pixels(data["obs"][rows][:, -1]).mean(0))

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
        """Bernoulli cross-entropy of the three frames ``x_{t-1}, x_t, x_{t+1}`` reconstructed
        from their own codes (the encoder's objective; the dynamics are fitted on the frozen
        codes by :meth:`fit_dynamics`, which :func:`ccmbrl.recipes.train_model` runs next).

        :param batch: ``obs``, ``action``, ``next_obs``
        :return: ``(loss, info)``
        """
        x = self._pixels(torch.cat([batch["obs"][:, -2:], batch["next_obs"][:, -1:]], 1))
        e = self._code(x)
        logits = self._frame_logits(e)
        bce = nn.functional.binary_cross_entropy_with_logits(logits, x, reduction="none")
        recon = bce.flatten(1).sum(1).mean() / 3.0
        return recon, {"train/reconstruction": recon.item(), "_z": self._latent(e[:, 0], e[:, 1])}

    def fit_dynamics(
        self,
        dataset: Any,
        *,
        epochs: int = 30,
        batch_size: int = 256,
        lr: float = 1e-3,
        plugins: Sequence[Any] = (),
        seed: int | None = None,
        **fit_kwargs: Any,
    ) -> list[dict[str, float]]:
        """Refit the inner dynamics / reward model on the frozen encoder's cached latents.

        The whole dataset is encoded once; then :func:`ccmbrl.training.fit` trains the inner
        :class:`~ccmbrl.models.MLP` (plugins such as ``ControllabilityLoss`` apply to it as to any
        model). Cheap: seconds for 15,000 transitions.

        :param dataset: a ``TransitionDataset`` of this model's env
        :param epochs: epochs of the inner fit
        :param batch_size: its batch size
        :param lr: its learning rate
        :param plugins: loss plugins for the inner fit
        :param seed: seed of the inner fit
        :param fit_kwargs: further :func:`~ccmbrl.training.fit` arguments
        :return: the inner fit's history
        """
        from ccmbrl.data import TransitionDataset
        from ccmbrl.training import dataset_tensors, fit

        self.eval()
        data = dataset_tensors(self, dataset)
        chunks = [
            self._latent_data({k: v[i : i + 2048] for k, v in data.items()})
            for i in range(0, len(data["obs"]), 2048)
        ]
        latents = {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}
        box = gym.spaces.Box(-np.inf, np.inf, (self.latent_dim,), np.float32)
        latent_ds = TransitionDataset.from_tensors(
            obs=latents["obs"],
            next_obs=latents["next_obs"],
            action=torch.as_tensor(dataset.action),
            reward=latents.get("reward"),
            terminated=latents.get("terminated"),
            observation_space=box,
            action_space=dataset.action_space,
        )
        history = fit(
            self.dynamics,
            latent_ds,
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            plugins=plugins,
            seed=seed,
            log_images=False,
            **fit_kwargs,
        )
        self.eval()
        return history
