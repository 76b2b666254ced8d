"""FrameAE: a pixel world model whose latent holds position *and* velocity by construction.

Each frame is encoded on its own (a shared per-frame encoder ``e``); the latent of an observation
``[x_{t-1}, x_t]`` is ``z = [e(x_t), s · (e(x_t) − e(x_{t-1}))]``: the position code and its
frame difference — or, for a code on the unit circle (``velocity="angle"``), the position and the
signed angle turned between the frames, ``z = [e(x_t), s · ∠(e(x_{t-1}), e(x_t))]``. A decoder
reconstructs every frame from its own code, so ``e`` is trained by reconstruction alone; the
velocity half needs no learning at all. Dynamics, reward and termination are an inner
:class:`~ccmbrl.models.MLP` on these latents, trained on detached codes (the decoupled recipe:
the encoder never bends to make the dynamics easy, and the inner model can be refitted on cached
latents in seconds with :func:`ccmbrl.recipes.fit_dynamics`, e.g. for a β sweep).

The model is composed of parts (:mod:`ccmbrl.models.frame_parts`), one per option: the pixel
pre-processing, the encoder (``encoder``), the position code (``circle``), the velocity coding
(``velocity``), the decoder and the inner dynamics.

Why: E2C's and a two-frame autoencoder's latents do not hold the pendulum's velocity, and
nothing plans without it (docs/why-control.md §4).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any

import torch
from torch import nn

from ccmbrl.models.base import Stage, WorldModel, register_model
from ccmbrl.models.frame_parts import (
    FRAME_ENCODERS,
    POSITION_CODES,
    VELOCITY_CODES,
    ConfigurationPosition,
    ConfigurationVelocity,
    FramePixels,
    Glimpse,
    SpatialSoftmaxEncoder,
    unit_float,
)
from ccmbrl.models.mlp import MLP, mlp

# SpatialSoftmaxEncoder: re-exported for code that imports it from here
__all__ = ["FrameAE", "SpatialSoftmaxEncoder", "frame_layout"]


@register_model
class FrameAE(WorldModel):
    """Per-frame autoencoder with a frame-difference velocity and an MLP latent dynamics model.

    Built from parts, each chosen once by a keyword (:mod:`ccmbrl.models.frame_parts`):
    :attr:`pixels` (``downsample``, ``blur``), :attr:`encoder` (``encoder``),
    :attr:`position_code` (``circle``), :attr:`velocity_code` (``velocity``,
    ``velocity_scale``), :attr:`decoder` and the inner :attr:`dynamics` (``dynamics_kwargs``).

    :param obs_shape: ``(frames, H, W)`` with ``frames >= 2``
    :param action_dim: model-side action size ``m``
    :param latent_dim: ``2 · (position_dim + glimpse)``, or ``3`` with ``velocity="angle"``,
        plus ``action_dim`` with ``previous_action`` (derived; accepted for a uniform interface;
        checked without the action part)
    :param position_dim: size ``k`` of the per-frame position code (``None``: 4, a flat code with
        room for two moving parts, the layout for an env whose geometry is not known)
    :param circle: project the position code onto the unit circle (``position_dim == 2``): the
        configuration space of a pendulum-like rotor is S¹, so a flat code must fold or tear it.
        Off by default: it is a fact of an env with one rotor, which :meth:`task_defaults`
        reads from its task (``Task.configuration``); a position on a circle cannot hold a
        translation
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
    :param encoder: ``"keypoints"`` (:class:`~ccmbrl.models.frame_parts.SpatialSoftmaxEncoder`)
        or ``"mlp"`` (an MLP on the pixels)
    :param downsample: average-pool each frame by this factor before encoding, and reconstruct
        the pooled frame (2: 48×48 → 24×24, 4× less compute; the rod is still several pixels)
    :param dynamics_kwargs: keyword arguments of the inner :class:`~ccmbrl.models.MLP`
        (``hidden``, ``layers``, ``ensemble``, ``termination``, ...), over
        :attr:`dynamics_defaults`
    :param keypoint_temperature: initial softmax temperature of the keypoint encoder
    :param configuration: the env's configuration space, ``"linear"`` or ``"angle"`` per
        coordinate (``Task.configuration``), e.g. ``("linear", "angle")`` for a cart-pole: the
        code gets one slot per coordinate (a number, or a unit 2-vector for an angle) and one
        velocity each (:class:`~ccmbrl.models.frame_parts.ConfigurationPosition`); it sets
        ``position_dim`` itself, and replaces ``circle`` and ``velocity`` (leave them unset)
    :param recon_focus: ``γ`` of an error-weighted reconstruction loss: each pixel's
        cross-entropy is weighted by ``|p − x|^γ`` (detached, mean weight 1 per frame), so the
        gradient goes to the pixels the code does not yet explain; 0 (default): the plain loss
    :param velocity_frames: how many of the observation's last frames read the velocity: the
        least-squares slope of their codes over time (2: the difference of the last two;
        ``None``, the default: every frame the env stacks, so the env's ``frames`` decides). A
        longer window averages out the code's noise where a part moves a fraction of a pixel
        per frame (the mountain cars' pixel envs stack 5 frames), at the price of a velocity
        that lags by ``(velocity_frames − 2) / 2`` frames; every frame of the window is
        reconstructed
    :param task_weight: ``λ`` of a task term in the autoencoder's loss: a small head on
        ``(z_t, a_t, z_{t+1})`` must predict the transition's reward (squared error on the
        data's standardised reward) and termination (cross-entropy), and its gradient reaches
        the encoder, so the code must keep what the reward and the episode's end depend on
        (the TD-MPC lead; the inner dynamics still fit their own heads on the frozen codes).
        0 (default): reconstruction alone
    :param glimpse: code entries for a :class:`~ccmbrl.models.frame_parts.Glimpse`: a
        full-resolution crop of half the frame's sides, centred where the frame differs most
        from the mean frame, encoded by its own encoder (``encoder``) and reconstructed by its
        own decoder, appended to the flat position code (its velocity too). A part that moves
        relative to the most salient object (a pole on its cart) then fills the crop instead of
        a few pixels of the pooled frame. 0 (default): none; flat codes only (not with
        ``circle`` or ``configuration``)
    :param previous_action: append the model-space action taken before the observation's last
        frame to the latent, ``z = [frame latent, a_{t-1}]``, and make the model recurrent
        (:attr:`is_recurrent`): the controller then fills that part with the action it returned
        before (:meth:`update`), and :meth:`transition` carries the new action into it. Why: an
        env that moves the positions with the *old* velocities (explicit Euler, Gymnasium's
        CartPole) shows a push only one frame later, so the frame pair alone is not a state;
        with ``a_{t-1}`` it is again (docs/why-control.md §8). Training data needs
        ``prev_action`` (:func:`ccmbrl.data.collect` and the agent's replay buffer write it).
        ``False`` (default): the latent of the frames alone
    """

    #: The recipe of :func:`ccmbrl.recipes.train_model`: 15 epochs of the autoencoder, then 60
    #: epochs of the inner dynamics on the frozen latents (docs/why-control.md §4). The agent's
    #: refits continue the trained autoencoder on the grown replay buffer for 15 passes (fewer
    #: learned worse, docs/agent.md), then fit the cheap latent dynamics for 100 (20 left the
    #: online swing-up far behind, docs/why-control.md §6), continuing their weights:
    #: ``refit_dynamics_reinit`` (fresh weights at every refit) was measured online and learned
    #: worse (docs/agent.md, "Fresh latent dynamics at every refit").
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
            "refit_dynamics_reinit": False,
        }
    )

    #: The inner dynamics' defaults: ReLU plans better on keypoint codes than SiLU and is cheaper,
    #: and a 64-wide reward head costs nothing in time-in-goal (docs/why-control.md §5).
    dynamics_defaults: dict[str, Any] = {"activation": "relu", "head_hidden": 64}

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        latent_dim: int | None = None,
        *,
        position_dim: int | None = None,
        circle: bool = False,
        velocity: str = "difference",
        velocity_scale: float = 4.0,
        hidden: int = 256,
        blur: float = 1.5,
        encoder: str = "keypoints",
        downsample: int = 2,
        dynamics_kwargs: dict[str, Any] | None = None,
        keypoint_temperature: float = 10.0,
        configuration: Sequence[str] | None = None,
        recon_focus: float = 0.0,
        velocity_frames: int | None = None,
        task_weight: float = 0.0,
        glimpse: int = 0,
        previous_action: bool = False,
    ) -> None:
        obs_shape = tuple(int(s) for s in obs_shape)
        _check_weight(task_weight, "task_weight", "reconstruction alone; e.g. 10 makes the code "
                      "predict the reward and termination")  # fmt: skip
        _check_weight(recon_focus, "recon_focus", "the plain reconstruction loss; e.g. 1 weights "
                      "each pixel by its error")  # fmt: skip
        if len(obs_shape) != 3 or obs_shape[0] < 2:
            raise ValueError(
                f"obs_shape={obs_shape} must be (frames >= 2, H, W): FrameAE reads the velocity "
                "from the last two frames (use a ccmbrl pixel env with frames=2)"
            )
        window = obs_shape[0] if velocity_frames is None else velocity_frames
        if (
            isinstance(window, bool)
            or not isinstance(window, int)
            or not 2 <= window <= obs_shape[0]
        ):
            raise ValueError(
                f"velocity_frames={velocity_frames!r} must be an integer from 2 to the "
                f"observation's {obs_shape[0]} frames: pass e.g. velocity_frames=2, or make the "
                "env with more frames (gym.make(id, frames=5))"
            )
        if isinstance(glimpse, bool) or not isinstance(glimpse, int) or glimpse < 0:
            raise ValueError(
                f"glimpse={glimpse!r} must be a whole number of code entries >= 0 (0: no "
                "glimpse; e.g. 2)"
            )
        if glimpse and (circle or configuration is not None):
            raise ValueError(
                f"glimpse={glimpse} extends a flat position code: leave circle and "
                f"configuration unset (got circle={circle!r}, configuration={configuration!r})"
            )
        if configuration is not None:
            position_code = ConfigurationPosition(configuration)
            k = position_code.dim
            if circle or velocity != "difference" or position_dim not in (None, k):
                raise ValueError(
                    f"configuration={tuple(configuration)!r} sets the code itself (position_dim "
                    f"{k}): leave position_dim, circle and velocity unset (got position_dim="
                    f"{position_dim!r}, circle={circle!r}, velocity={velocity!r})"
                )
            velocity_code = ConfigurationVelocity(configuration, velocity_scale)
            configuration = position_code.configuration
        else:
            k = 4 if position_dim is None else int(position_dim)
            position_code = POSITION_CODES[bool(circle)](k + glimpse)
            if velocity not in VELOCITY_CODES:
                names = " or ".join(map(repr, VELOCITY_CODES))
                raise ValueError(f"velocity={velocity!r} is unknown: use {names}")
            velocity_code = VELOCITY_CODES[velocity](k + glimpse, velocity_scale)
        if velocity_code.needs_circle and not circle:
            raise ValueError(
                f"velocity={velocity!r} needs circle=True (an angle between codes on the unit "
                "circle): or pass velocity='difference'"
            )
        n = k + glimpse + velocity_code.size
        if not isinstance(previous_action, bool):
            raise ValueError(
                f"previous_action={previous_action!r} must be True or False (True: the latent "
                "also holds the action taken before the last frame)"
            )
        extra = int(action_dim) if previous_action else 0
        if latent_dim is not None and int(latent_dim) != n + extra:
            rule = velocity_code.latent_rule + (" + action_dim" if extra else "")
            raise ValueError(f"latent_dim={latent_dim} must be {rule} = {n + extra}")
        if encoder not in FRAME_ENCODERS:
            names = " or ".join(map(repr, FRAME_ENCODERS))
            raise ValueError(f"encoder={encoder!r} is unknown: use {names}")
        pixels = FramePixels(obs_shape[1:], downsample, blur)
        super().__init__(obs_shape, action_dim, n + extra)
        #: size of the frames' part of the latent (the whole latent without ``previous_action``)
        self.frame_latent_dim = n
        self.previous_action = previous_action
        #: with ``previous_action`` the controller carries the action into the latent
        self.is_recurrent = previous_action
        self.position_dim, self.circle, self.velocity = k, bool(circle), velocity
        self.velocity_scale, self.hidden = velocity_code.scale, int(hidden)
        # stored merged, so a saved model rebuilds the same inner network if the defaults move
        self.dynamics_kwargs = {**self.dynamics_defaults, **(dynamics_kwargs or {})}
        self.keypoint_temperature = float(keypoint_temperature)
        self.configuration = configuration
        self.recon_focus = float(recon_focus)
        self.velocity_frames = int(window)
        # Least-squares slope of W equally spaced codes as a weighted sum of the W − 1 successive
        # per-frame velocities: weights ∝ j (W − j), j = 1 … W − 1 (one weight of 1 for W = 2).
        j = torch.arange(1, window, dtype=torch.float32)
        slope = j * (window - j)
        self.register_buffer("slope_weights", slope / slope.sum(), persistent=False)
        self.downsample, self.blur, self.encoder_kind = int(downsample), float(blur), encoder
        self.frame_shape = pixels.frame_shape
        self.pixels = pixels
        # The mean frame (set from the data by prepare): the encoder sees the deviation from it and
        # the decoder predicts logits around it, so training starts past the mean-image plateau.
        self.register_buffer("mean_frame", torch.full((pixels.pixels,), 0.5))
        self.encoder = FRAME_ENCODERS[encoder](
            self.frame_shape, k, hidden=self.hidden, temperature=self.keypoint_temperature
        )
        self.position_code = position_code
        self.velocity_code = velocity_code
        self.decoder = mlp([k, self.hidden, self.hidden, pixels.pixels], "relu")
        self.glimpse = int(glimpse)
        if self.glimpse:
            self.glimpse_part = Glimpse(obs_shape[1:], self.blur)
            self.glimpse_encoder = FRAME_ENCODERS[encoder](
                self.glimpse_part.crop_shape,
                self.glimpse,
                hidden=self.hidden,
                temperature=self.keypoint_temperature,
            )
            n_crop = self.glimpse_part.pixels
            self.glimpse_decoder = mlp([self.glimpse, self.hidden, self.hidden, n_crop], "relu")
            self.register_buffer("glimpse_mean", torch.full((n_crop,), 0.5))
        self.dynamics = self.new_dynamics()
        self.task_weight = float(task_weight)
        if self.task_weight:
            # outputs: the standardised reward and the termination logit
            self.task_head = mlp([2 * n + action_dim, 64, 64, 2], "relu")
            self.register_buffer("reward_stats", torch.tensor([0.0, 1.0]))  # mean, scale
        self.register_load_state_dict_pre_hook(_drop_saved_blur_taps)

    def new_dynamics(self, **overrides: Any) -> MLP:
        """A freshly initialised inner dynamics model (``dynamics_kwargs``), from torch's global
        generator: the first one, and each refit's (:func:`ccmbrl.recipes.fit_dynamics` with
        ``reinit=True``).

        :param overrides: :class:`~ccmbrl.models.MLP` arguments replacing ``dynamics_kwargs``'
            (e.g. ``ensemble=5``)
        :return: the new, untrained MLP on the latent
        """
        return MLP((self.latent_dim,), self.action_dim, **{**self.dynamics_kwargs, **overrides})

    @property
    def has_reward(self) -> bool:  # type: ignore[override]
        """Whether the inner dynamics model has a reward head."""
        return self.dynamics.has_reward

    @classmethod
    def task_defaults(cls, task: Any) -> dict[str, Any]:
        """The latent layout for the task's configuration space (:func:`frame_layout` of
        ``task.configuration``, or the task's own ``pixel_model_kwargs`` where it sets them), a
        termination head for envs that terminate, and ``previous_action`` for an env whose
        frames show an action one step late (``task.action_lag``: explicit Euler).

        :param task: the env's :class:`ccmbrl.tasks.Task` or ``None``
        :return: keyword arguments
        """
        if task is None:
            return {}
        chosen = dict(getattr(task, "pixel_model_kwargs", None) or {})
        layout = chosen or frame_layout(getattr(task, "configuration", ()))
        lag = int(getattr(task, "action_lag", 0))
        if lag > 1:
            raise ValueError(
                f"{task.base_id}'s frames show an action {lag} steps late (action_lag={lag}): "
                "FrameAE's latent carries one previous action (previous_action=True) and cannot "
                "make such frames a state; stack its observation differently or use a "
                "recurrent model"
            )
        memory = {"previous_action": True} if lag else {}
        return {**layout, **memory, "dynamics_kwargs": {"termination": bool(task.terminates)}}

    @classmethod
    def merge_task_defaults(
        cls, defaults: dict[str, Any], kwargs: dict[str, Any]
    ) -> dict[str, Any]:
        """The task's defaults, then the caller's arguments; a caller who sets the code's shape
        (``position_dim`` or ``configuration``) replaces the task's whole layout, which would
        otherwise contradict it (the task's circle next to a caller's 4-D code).

        :param defaults: :meth:`task_defaults` of the env's task
        :param kwargs: the caller's arguments
        :return: the merged arguments
        """
        if kwargs.keys() & {"position_dim", "configuration"}:
            layout = {"position_dim", "circle", "velocity", "configuration"}
            defaults = {k: v for k, v in defaults.items() if k not in layout}
        return {**defaults, **kwargs}

    def recipe_stages(self, *, refit: bool = False) -> list[Stage]:
        """The decoupled recipe: ``"model"`` (the autoencoder and its dynamics, without the loss
        plugins), then ``"dynamics"`` (:func:`ccmbrl.recipes.fit_dynamics` on the frozen codes,
        where the plugins — e.g. the controllability regulariser — apply), with
        :attr:`train_defaults`.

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
                reinit=refit and bool(r.get("refit_dynamics_reinit", False)),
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
            **({"configuration": list(self.configuration)} if self.configuration else {}),
            **({"recon_focus": self.recon_focus} if self.recon_focus else {}),
            **({"task_weight": self.task_weight} if self.task_weight else {}),
            "velocity_frames": self.velocity_frames,
            **({"glimpse": self.glimpse} if self.glimpse else {}),
            **({"previous_action": True} if self.previous_action else {}),
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> FrameAE:
        """Rebuild from a saved config; a file written before ``velocity_frames`` read the
        velocity from the last two frames, whatever the observation held.

        :param config: the saved constructor arguments
        :return: the model
        """
        return cls(**{"velocity_frames": 2, **config})

    # -- codes ---------------------------------------------------------------------------------
    def _inputs(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """What the codes are learned on: the pooled frames, and the glimpses (or ``None``)."""
        frames = unit_float(frames.to(self.device))  # once, for both parts
        return self.pixels(frames), self.glimpse_part(frames) if self.glimpse else None

    def _code(self, pixels: torch.Tensor, crops: torch.Tensor | None = None) -> torch.Tensor:
        e = self.encoder(pixels - self.mean_frame)
        if crops is not None:
            e = torch.cat([e, self.glimpse_encoder(crops - self.glimpse_mean)], -1)
        return self.position_code(e)

    def _frame_logits(self, e: torch.Tensor) -> torch.Tensor:
        mean = self.mean_frame.clamp(1e-3, 1 - 1e-3)
        return self.decoder(e[..., : self.position_dim]) + torch.log(mean / (1 - mean))

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Position codes ``(..., k + glimpse)`` of single frames ``(..., H, W)`` (uint8 or
        [0, 1] floats).

        :param frames: frames
        :return: codes
        """
        return self._code(*self._inputs(frames))

    def _earlier_code(self, e_now: torch.Tensor, vel: torch.Tensor, steps: int) -> torch.Tensor:
        """The position code ``steps`` frames before ``e_now`` at the (unscaled) velocity."""
        return self.velocity_code.earlier(e_now, vel, steps)

    def window_latent(self, e: torch.Tensor) -> torch.Tensor:
        """The latent of the codes of the velocity window: the last code and the least-squares
        slope of the window's per-frame velocities (for two codes, the velocity coding itself).

        :param e: codes ``(..., velocity_frames, k)``, oldest first
        :return: latents ``(..., latent_dim)``
        """
        if e.shape[-2] == 2:
            return self.velocity_code(e[..., 0, :], e[..., 1, :])
        steps = [self.velocity_code(e[..., i, :], e[..., i + 1, :]) for i in range(e.shape[-2] - 1)]
        vel = sum(w * self.velocity_code.split(z)[1] for w, z in zip(self.slope_weights, steps))
        e_now = self.velocity_code.split(steps[-1])[0]
        return torch.cat([e_now, self.velocity_code.scale * vel], -1)

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """A point mass at ``[e(x_t), s · (e(x_t) − e(x_{t-1}))]`` (or the angle form; with
        ``velocity_frames > 2`` the velocity is the slope over the window). With
        ``previous_action`` the action part is zeros: an observation alone does not show the
        action before it (:meth:`update` fills it in).

        :param obs: observations ``(..., F, H, W)``, uint8 or float in [0, 1]
        :return: Normal with batch shape ``(..., latent_dim)``
        """
        z = self._frames_latent(obs)
        if self.previous_action:  # unknown here: zeros, as at an episode's first step
            z = torch.cat([z, z.new_zeros(*z.shape[:-1], self.action_dim)], -1)
        return torch.distributions.Normal(z, torch.full_like(z, 1e-6), validate_args=False)

    def _frames_latent(self, obs: torch.Tensor) -> torch.Tensor:
        """The latent of the observation's frames (of its velocity window), without an action."""
        x = self.preprocess(obs)
        return self.window_latent(self.encode_frames(x[..., -self.velocity_frames :, :, :]))

    def update(self, belief: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The latent of ``obs``; with ``previous_action``, its action part is ``action`` (the
        model-space action taken before ``obs``'s last frame, zeros at an episode's first step).

        :param belief: the latent before (unused: the frames hold the rest)
        :param obs: observations ``(B, F, H, W)``
        :param action: model-space actions ``(B, m)``
        :return: latents ``(B, latent_dim)``
        """
        z = self._frames_latent(obs)
        if not self.previous_action:
            return z
        return self._with_previous(z, torch.as_tensor(action).reshape(len(z), -1))

    def _with_previous(self, z: torch.Tensor, action: Any) -> torch.Tensor:
        """The frames' latents with the previous actions appended (``previous_action`` only)."""
        if not self.previous_action:
            return z
        action = None if action is None else torch.as_tensor(action, dtype=z.dtype, device=z.device)
        if action is None or torch.isnan(action).any():
            raise ValueError(
                "FrameAE(previous_action=True) needs each transition's prev_action (the "
                "model-space action before obs's last frame), and the data has "
                f"{'none' if action is None else 'NaN (unknown) rows'}: collect it with "
                "ccmbrl.data.collect or an MPCAgent, which write it (a dataset saved by an older "
                "ccmbrl has none), or build the model without previous_action"
            )
        return torch.cat([z, action], -1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Pixel probabilities of the frames ``(..., F, H, W)``: the current frame from the
        position code, the earlier ones from the position moved back by the velocity (decoded at
        the pooled resolution, upsampled bilinearly).

        :param z: latents ``(..., latent_dim)``
        :return: probabilities
        """
        F = self.obs_shape[0]
        probs = torch.sigmoid(self.frame_logits(z)).reshape(-1, F, *self.frame_shape)
        return self.pixels.restore(probs).reshape(*z.shape[:-1], *self.obs_shape)

    def frame_logits(self, z: torch.Tensor) -> torch.Tensor:
        """Logits of the pre-processed frames (``pixels``: pooled, blurred, flattened) of the
        observation whose latent is ``z``: the current frame from the position code, the
        earlier ones from the position moved back by the velocity.

        :param z: latents ``(..., latent_dim)``
        :return: logits ``(..., F, pixels)``
        """
        F = self.obs_shape[0]
        e_now, vel = self.velocity_code.split(z[..., : self.frame_latent_dim])
        codes = torch.stack(
            [self.velocity_code.earlier(e_now, vel, F - 1 - i) for i in range(F)], -2
        )
        return self._frame_logits(codes)

    # -- dynamics (the inner model) ------------------------------------------------------------
    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Next latent mean from the inner MLP.

        :param z: latents ``(..., latent_dim)``
        :param a: model-space actions ``(..., m)``
        :return: next latents (with ``previous_action``: their action part is ``a``)
        """
        z_next = self.dynamics.transition(z, a)
        if not self.previous_action:
            return z_next
        return torch.cat([z_next[..., : self.frame_latent_dim], a.to(z_next.dtype)], -1)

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
        :return: ``(A, B)`` (with ``previous_action``: the action part's rows are ``[0, I]``,
            as :meth:`transition` copies the action there)
        """
        A, B = self.dynamics.linearize(z, a)
        if not self.previous_action:
            return A, B
        n, m = self.frame_latent_dim, self.action_dim
        eye = torch.eye(m, dtype=B.dtype, device=B.device).expand(*B.shape[:-2], m, m)
        A = torch.cat([A[..., :n, :], torch.zeros_like(A[..., n:, :])], -2)
        return A, torch.cat([B[..., :n, :], eye], -2)

    # -- training ------------------------------------------------------------------------------
    def latent_transitions(
        self, data: Mapping[str, torch.Tensor], chunk: int = 2048
    ) -> dict[str, torch.Tensor]:
        """The frozen codes of a dataset's transitions, for the inner model: ``obs`` and
        ``next_obs`` as latents (detached), ``action`` and any ``reward`` / ``terminated`` as
        given.

        :param data: tensors of first dimension N: ``obs``, ``next_obs``, ``action``, optional
            ``reward`` and ``terminated`` (e.g. :func:`ccmbrl.training.dataset_tensors`); with
            ``previous_action`` also ``prev_action``, which goes into the ``obs`` latents (and
            ``action`` into the ``next_obs`` latents)
        :param chunk: transitions encoded at a time (bounds the memory)
        :return: tensors of first dimension N
        """
        chunks, w = [], self.velocity_frames
        for i in range(0, len(data["obs"]), chunk):
            obs, nxt = data["obs"][i : i + chunk], data["next_obs"][i : i + chunk]
            with torch.no_grad():
                e = self.encode_frames(torch.cat([obs[:, -w:], nxt[:, -1:]], 1))
            action, prev = data["action"][i : i + chunk], data.get("prev_action")
            prev = None if prev is None else prev[i : i + chunk]
            out = {
                "obs": self._with_previous(self.window_latent(e[:, :w]), prev),
                "next_obs": self._with_previous(self.window_latent(e[:, 1:]), action),
                "action": action,
            }
            for key in ("reward", "terminated"):
                if data.get(key) is not None:
                    out[key] = data[key][i : i + chunk]
            chunks.append(out)
        return {key: torch.cat([c[key] for c in chunks]) for key in chunks[0]}

    def prepare(self, data: Mapping[str, torch.Tensor]) -> None:
        """Set the mean frame from (a subsample of) the data, and with ``task_weight`` the
        reward's mean and scale.

        :param data: the dataset's tensors
        """
        n = len(data["obs"])
        rows = torch.linspace(0, n - 1, min(n, 4096)).long()
        frames = data["obs"][rows][:, -1].to(self.device)
        self.mean_frame.copy_(self.pixels(frames).mean(0))
        if self.glimpse:
            self.glimpse_part.mean_frame.copy_(unit_float(frames).mean(0))  # the crops' centres
            self.glimpse_mean.copy_(self.glimpse_part(frames).mean(0))
        if self.task_weight and data.get("reward") is not None:
            r = data["reward"].float()
            std = r.std() if len(r) > 1 else r.new_ones(())
            # a constant reward (the cart-pole's 1 per step) leaves nothing to predict
            self.reward_stats.copy_(torch.stack([r.mean(), torch.where(std > 1e-6, std, 1.0)]))

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
        """Bernoulli cross-entropy of the frames of the velocity window and the next frame
        (``x_{t-1}, x_t, x_{t+1}`` for a window of two) reconstructed from their own codes (the
        encoder's objective; the dynamics are fitted on the frozen codes by
        :func:`ccmbrl.recipes.fit_dynamics`, which :func:`~ccmbrl.recipes.train_model` runs
        next).

        With ``task_weight`` the loss adds ``λ`` times the task head's error on the batch's
        ``reward`` and ``terminated`` (those present).

        :param batch: ``obs``, ``action``, ``next_obs`` (and ``reward``, ``terminated``)
        :return: ``(loss, info)``
        """
        window = self.velocity_frames
        frames = torch.cat([batch["obs"][:, -window:], batch["next_obs"][:, -1:]], 1)
        x, crops = self._inputs(frames)
        e = self._code(x, crops)
        logits = self._frame_logits(e)
        bce = nn.functional.binary_cross_entropy_with_logits(logits, x, reduction="none")
        if self.recon_focus:
            # Why: a code that holds only the big part (the cart) already explains most pixels;
            # weighting each pixel by its error (focal-loss style, mean weight 1 per frame) puts
            # the gradient on the pixels the code does not yet explain (a thin pole's).
            err = (torch.sigmoid(logits) - x).abs().detach() + 1e-3
            w = err.pow(self.recon_focus)
            bce = bce * (w / w.mean(-1, keepdim=True))
        recon = bce.flatten(1).sum(1).mean() / (window + 1)
        info: dict[str, Any] = {"train/reconstruction": recon.item()}
        if crops is not None:
            mean = self.glimpse_mean.clamp(1e-3, 1 - 1e-3)
            crop_logits = self.glimpse_decoder(e[..., self.position_dim :])
            crop_logits = crop_logits + torch.log(mean / (1 - mean))
            glimpse = nn.functional.binary_cross_entropy_with_logits(
                crop_logits, crops, reduction="none"
            )
            glimpse = glimpse.flatten(1).sum(1).mean() / (window + 1)
            info["train/glimpse"] = glimpse.item()
            recon = recon + glimpse
        z = self.window_latent(e[:, :window])
        info["_z"] = self._with_previous(z, batch.get("prev_action"))
        if not self.task_weight:
            return recon, info
        a = batch["action"].to(self.device)
        out = self.task_head(torch.cat([z, a, self.window_latent(e[:, 1:])], -1))
        task = out.new_zeros(())
        if batch.get("reward") is not None:
            mean, scale = self.reward_stats
            target = (batch["reward"].to(self.device).float() - mean) / scale
            task = task + nn.functional.mse_loss(out[:, 0], target)
        if batch.get("terminated") is not None:
            done = batch["terminated"].to(self.device).float()
            task = task + nn.functional.binary_cross_entropy_with_logits(out[:, 1], done)
        info["train/task"] = task.item()
        return recon + self.task_weight * task, info


def _check_weight(value: Any, name: str, zero: str) -> None:
    """Refuse a loss weight that is not a finite number >= 0 (``zero``: what 0 means)."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not 0.0 <= float(value) < float("inf")
    ):
        raise ValueError(f"{name}={value!r} must be a finite number >= 0 (0: {zero})")


def frame_layout(configuration: Sequence[str]) -> dict[str, Any]:
    """FrameAE's latent layout for an env's configuration space (``Task.configuration``: one
    ``"angle"`` or ``"linear"`` per configuration coordinate).

    One angle (a rotor, e.g. the pendulum): a position on the unit circle and the angle turned
    as the velocity. One linear coordinate (the mountain cars): a 1-D position and its frame
    difference. Anything else, and an unknown configuration (``()``): a flat 4-D code and its
    frame difference, with room for two moving parts.

    :param configuration: the kinds of the configuration coordinates
    :return: ``position_dim``, ``circle`` (and ``velocity`` for one angle)
    """
    kinds = tuple(configuration)
    unknown = [kind for kind in kinds if kind not in ("angle", "linear")]
    if unknown:
        raise ValueError(
            f"configuration={kinds!r} holds {unknown[0]!r}: give each configuration coordinate "
            "as 'angle' or 'linear', e.g. ('linear', 'angle') for a cart-pole"
        )
    if kinds == ("angle",):
        return {"position_dim": 2, "circle": True, "velocity": "angle"}
    if kinds == ("linear",):
        return {"position_dim": 1, "circle": False}
    return {"position_dim": 4, "circle": False}


def _drop_saved_blur_taps(module: nn.Module, state_dict: dict, prefix: str, *args: Any) -> None:
    """Files saved before FrameAE was built from parts hold the blur taps as ``blur_taps``; the
    blur part recomputes them from ``blur``, so the saved copy is dropped."""
    state_dict.pop(prefix + "blur_taps", None)
