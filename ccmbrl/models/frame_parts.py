"""The parts :class:`~ccmbrl.models.FrameAE` is built from, one small module per option.

A FrameAE composes, in order:

- :class:`FramePixels`: frames → the pooled, blurred pixel vectors the codes are learned on
  (``downsample``, ``blur``; :class:`GaussianBlur` is its blur);
- optionally a :class:`Glimpse` (``glimpse``): a full-resolution crop of each frame around where
  it differs most from the mean frame, encoded into code entries of its own;
- an encoder, pixels → a ``k``-vector per frame, from :data:`FRAME_ENCODERS` (``encoder``):
  :class:`SpatialSoftmaxEncoder` (``"keypoints"``) or an MLP (``"mlp"``);
- a position code from :data:`POSITION_CODES` (``circle``): :class:`FlatPosition` leaves the
  encoder's vector as it is, :class:`CirclePosition` puts it on the unit circle;
- a velocity coding from :data:`VELOCITY_CODES` (``velocity``): how the latent holds the motion
  between the last two frames, :class:`DifferenceVelocity` or :class:`AngleVelocity`;
  or, with ``configuration=``, :class:`ConfigurationPosition` and :class:`ConfigurationVelocity`
  together: one slot per configuration coordinate of the env (a number, or a unit 2-vector for
  an angle) and its own velocity;
- a decoder and the inner latent dynamics (:class:`~ccmbrl.models.MLP`), kept as plain modules
  in the model.

Each part is chosen once, in the constructor, so FrameAE's forward paths hold no option branches.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from ccmbrl.models.mlp import mlp

__all__ = [
    "FRAME_ENCODERS",
    "POSITION_CODES",
    "VELOCITY_CODES",
    "AngleVelocity",
    "CirclePosition",
    "ConfigurationPosition",
    "ConfigurationVelocity",
    "DifferenceVelocity",
    "FlatPosition",
    "FramePixels",
    "GaussianBlur",
    "Glimpse",
    "SpatialSoftmaxEncoder",
    "keypoint_encoder",
    "mlp_encoder",
    "unit_float",
]


# -- pixels ----------------------------------------------------------------------------------------
def unit_float(frames: torch.Tensor) -> torch.Tensor:
    """Frames as floats in [0, 1]: uint8 divided by 255, floats as they are.

    :param frames: uint8 or float frames
    :return: float frames
    """
    return frames.float().div(255.0) if frames.dtype == torch.uint8 else frames.float()


class GaussianBlur(nn.Module):
    """A separable Gaussian blur of single-channel images ``(N, 1, h, w)``.

    Replicate padding keeps a white border white. The taps are a function of ``sigma`` alone, so
    they are not saved with the model (``sigma`` is in its config).

    :param sigma: standard deviation in pixels, > 0
    """

    def __init__(self, sigma: float) -> None:
        super().__init__()
        sigma = float(sigma)
        if not sigma > 0:
            raise ValueError(f"sigma={sigma!r} must be > 0: leave the blur out for none")
        radius = max(1, int(math.ceil(3 * sigma)))
        taps = torch.exp(-0.5 * (torch.arange(-radius, radius + 1) / sigma) ** 2)
        self.register_buffer("taps", taps / taps.sum(), persistent=False)
        self.radius = radius

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Blur images.

        :param x: images ``(N, 1, h, w)``
        :return: blurred images, same shape
        """
        r = self.radius
        y = nn.functional.pad(x, (r, r, r, r), mode="replicate")
        y = nn.functional.conv2d(y, self.taps.view(1, 1, 1, -1))
        return nn.functional.conv2d(y, self.taps.view(1, 1, -1, 1))


class FramePixels(nn.Module):
    """Frames ``(..., H, W)`` (uint8 or [0, 1] floats) → pooled, blurred, flattened floats
    ``(..., h·w)``: what FrameAE's encoder reads and its decoder reconstructs; :meth:`restore`
    brings decoded frames back to the full size.

    :param size: ``(H, W)`` of the env's frames
    :param downsample: average-pool factor (1: none); must divide ``H`` and ``W``
    :param blur: Gaussian blur standard deviation in pooled pixels (0: none)
    """

    def __init__(self, size: tuple[int, int], downsample: int = 2, blur: float = 1.5) -> None:
        super().__init__()
        h, w = (int(s) for s in size)
        d = int(downsample)
        if d < 1 or h % d or w % d:
            raise ValueError(
                f"downsample={downsample!r} must be a positive integer dividing the frame size "
                f"{(h, w)}"
            )
        if not float(blur) >= 0:
            raise ValueError(f"blur={blur!r} must be >= 0 (0: no blur)")
        self.size = (h, w)
        self.frame_shape = (h // d, w // d)
        self.pool: nn.Module = nn.AvgPool2d(d) if d > 1 else nn.Identity()
        self.unpool: nn.Module = (
            nn.Upsample(size=self.size, mode="bilinear", align_corners=False)
            if d > 1
            else nn.Identity()
        )
        self.blur: nn.Module = GaussianBlur(blur) if float(blur) > 0 else nn.Identity()

    @property
    def pixels(self) -> int:
        """Pixels per pooled frame, ``h·w``."""
        return self.frame_shape[0] * self.frame_shape[1]

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Pooled, blurred, flattened frames.

        :param frames: ``(..., H, W)``, uint8 or floats in [0, 1], on the module's device
        :return: floats ``(..., h·w)``
        """
        x = unit_float(frames)
        lead = x.shape[:-2]
        x = self.blur(self.pool(x.reshape(-1, 1, *x.shape[-2:])))
        return x.reshape(*lead, self.pixels)

    def restore(self, frames: torch.Tensor) -> torch.Tensor:
        """Pooled frames ``(N, F, h, w)`` at the full size ``(N, F, H, W)`` (bilinear).

        :param frames: pooled frames
        :return: frames at the env's size
        """
        return self.unpool(frames)


class Glimpse(nn.Module):
    """Frames ``(..., H, W)`` → a full-resolution crop of each, ``(..., H/2 · W/2)`` blurred and
    flattened, centred where the frame differs most from the mean frame.

    The centre is a fixed attention, not learned: the softmax-weighted centroid (temperature
    :attr:`sharpness`) of the blurred ``|x − mean|``, i.e. the object that stands out most from
    the background (a cart-pole's black cart), then a few mean-shift steps on ``|x − mean|``
    in a Gaussian window of :attr:`locate_blur` pixels, so faint objects elsewhere (the mean
    frame's ghosts of the object) do not pull the centre off it. Inside the crop that object
    stays put, so what still varies is what moves *relative to it* (the pole): a code of the
    crop must hold that part, which a code of the whole frame can leave out because it covers
    few of its pixels (docs/why-control.md §8).

    :param size: ``(H, W)`` of the env's frames (both even)
    :param blur: Gaussian blur of the crop, in full-resolution pixels (0: none)
    """

    #: Softmax temperature of the centre over the blurred deviation from the mean frame (in
    #: [0, 1] intensity): high enough that the strongest object outweighs a faint, wide one.
    sharpness = 30.0
    #: Blur (pixels) of the deviation map the centre is read from (smooths anti-aliased edges),
    #: and the mean-shift window's standard deviation.
    locate_blur = 2.0
    #: Mean-shift steps after the softmax centroid.
    locate_steps = 3

    def __init__(self, size: tuple[int, int], blur: float = 1.5) -> None:
        super().__init__()
        h, w = (int(s) for s in size)
        if h % 2 or w % 2 or h < 8 or w < 8:
            raise ValueError(
                f"a glimpse needs even frame sides of at least 8 pixels (got {(h, w)}): render "
                "the env at e.g. image_size=(80, 80), or pass glimpse=0"
            )
        if not float(blur) >= 0:
            raise ValueError(f"blur={blur!r} must be >= 0 (0: no blur)")
        self.size, self.crop_shape = (h, w), (h // 2, w // 2)
        self.locate = GaussianBlur(self.locate_blur)
        self.blur: nn.Module = GaussianBlur(blur) if float(blur) > 0 else nn.Identity()
        self.register_buffer("mean_frame", torch.full((h, w), 0.5))  # set from the data
        ys, xs = torch.meshgrid(
            torch.arange(h, dtype=torch.float32),
            torch.arange(w, dtype=torch.float32),
            indexing="ij",
        )
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], -1), False)
        ch, cw = self.crop_shape
        # crop offsets from the centre, in pixels
        oy, ox = torch.meshgrid(
            torch.arange(ch, dtype=torch.float32) - (ch - 1) / 2,
            torch.arange(cw, dtype=torch.float32) - (cw - 1) / 2,
            indexing="ij",
        )
        self.register_buffer("offsets", torch.stack([ox, oy], -1), False)  # (ch, cw, 2)

    @property
    def pixels(self) -> int:
        """Pixels per crop."""
        return self.crop_shape[0] * self.crop_shape[1]

    def centres(self, frames: torch.Tensor) -> torch.Tensor:
        """The crop centres ``(N, 2)`` (pixel ``x, y``) of frames ``(N, H, W)`` in [0, 1].

        :param frames: float frames
        :return: centres
        """
        dev = (frames - self.mean_frame).abs().flatten(1)
        smooth = self.locate(dev.view(-1, 1, *self.size)).flatten(1)
        at = torch.softmax(self.sharpness * smooth, -1) @ self.grid
        for _ in range(self.locate_steps):
            d2 = (self.grid - at[:, None, :]).square().sum(-1)
            w = dev * torch.exp(-0.5 * d2 / self.locate_blur**2) + 1e-12
            at = (w @ self.grid) / w.sum(1, keepdim=True)
        return at

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Blurred, flattened crops of frames ``(..., H, W)`` (uint8 or [0, 1] floats).

        :param frames: frames
        :return: floats ``(..., crop pixels)``
        """
        x = unit_float(frames)
        lead = x.shape[:-2]
        x = x.reshape(-1, *self.size)
        with torch.no_grad():
            at = self.centres(x)[:, None, None, :] + self.offsets  # (N, ch, cw, 2) pixels
            h, w = self.size
            grid = at / at.new_tensor([w - 1, h - 1]) * 2 - 1
        crops = nn.functional.grid_sample(
            x.unsqueeze(1), grid, align_corners=True, padding_mode="border"
        )
        return self.blur(crops).reshape(*lead, self.pixels)


# -- encoders --------------------------------------------------------------------------------------
class SpatialSoftmaxEncoder(nn.Module):
    """Conv features → a softmax over pixels per channel → expected ``(x, y)`` per channel
    ("keypoints", Finn et al. 2016, deep spatial autoencoders) → a linear map to the code.

    Keypoints move linearly with the objects in the frame, so a rotating rod's tip gives
    ``(sin θ, cos θ)`` directly: far easier to learn than an MLP on raw pixels
    (docs/why-control.md).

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


def keypoint_encoder(
    frame_shape: tuple[int, int], out: int, *, hidden: int, temperature: float
) -> nn.Module:
    """FrameAE's ``encoder="keypoints"``: a :class:`SpatialSoftmaxEncoder`.

    :param frame_shape: ``(h, w)`` of the pooled frames
    :param out: code size ``k``
    :param hidden: unused (the keypoint encoder's width is its conv stack)
    :param temperature: initial softmax temperature
    :return: the encoder, ``(..., h·w) → (..., k)``
    """
    return SpatialSoftmaxEncoder(frame_shape, out, temperature)


def mlp_encoder(
    frame_shape: tuple[int, int], out: int, *, hidden: int, temperature: float
) -> nn.Module:
    """FrameAE's ``encoder="mlp"``: two ReLU hidden layers on the flattened pixels.

    :param frame_shape: ``(h, w)`` of the pooled frames
    :param out: code size ``k``
    :param hidden: width of the hidden layers
    :param temperature: unused (no softmax)
    :return: the encoder, ``(..., h·w) → (..., k)``
    """
    return mlp([frame_shape[0] * frame_shape[1], hidden, hidden, out], "relu")


#: FrameAE's ``encoder`` keyword → the builder of that encoder part.
FRAME_ENCODERS: dict[str, Callable[..., nn.Module]] = {
    "keypoints": keypoint_encoder,
    "mlp": mlp_encoder,
}


# -- position codes --------------------------------------------------------------------------------
class FlatPosition(nn.Module):
    """The encoder's ``k``-vector as the position code (``circle=False``): room for any layout,
    the default for an env whose geometry is not known.

    :param dim: code size ``k >= 1``
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"position_dim={dim!r} must be a positive integer")
        self.dim = dim

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        """:param e: encoder outputs ``(..., k)``; :return: the same codes"""
        return e


class CirclePosition(nn.Module):
    """The encoder's 2-vector projected onto the unit circle (``circle=True``): the configuration
    space of a rotor is S¹, which a flat code must fold or tear.

    :param dim: code size; must be 2
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim != 2:
            raise ValueError(f"circle=True needs position_dim=2 (got {dim}): or pass circle=False")
        self.dim = dim

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        """:param e: encoder outputs ``(..., 2)``; :return: unit vectors ``(..., 2)``"""
        return e / e.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def _check_configuration(configuration: Sequence[str]) -> tuple[str, ...]:
    kinds = tuple(configuration)
    bad = [kind for kind in kinds if kind not in ("angle", "linear")]
    if not kinds or bad:
        raise ValueError(
            f"configuration={kinds!r} must name each configuration coordinate 'angle' or "
            "'linear', e.g. ('linear', 'angle') for a cart-pole"
        )
    return kinds


def _slots(kinds: tuple[str, ...]) -> list[tuple[str, int]]:
    """``(kind, first code index)`` per coordinate: a linear one takes 1 entry, an angle 2."""
    out, i = [], 0
    for kind in kinds:
        out.append((kind, i))
        i += 2 if kind == "angle" else 1
    return out


class ConfigurationPosition(nn.Module):
    """One slot of the code per configuration coordinate (``configuration=``): a number for a
    ``"linear"`` one, a unit 2-vector for an ``"angle"``. The encoder's linear head can point an
    angle slot along a difference of keypoints (a pole's tip minus its cart), so a rotor riding
    on a translating part still gets a code on S¹.

    :param configuration: ``"linear"`` / ``"angle"`` per configuration coordinate
    """

    def __init__(self, configuration: Sequence[str]) -> None:
        super().__init__()
        self.configuration = _check_configuration(configuration)
        self.slots = _slots(self.configuration)
        self.dim = sum(2 if kind == "angle" else 1 for kind in self.configuration)

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        """:param e: encoder outputs ``(..., dim)``; :return: codes, angle slots on the circle"""
        parts = []
        for kind, i in self.slots:
            if kind == "angle":
                v = e[..., i : i + 2]
                parts.append(v / v.norm(dim=-1, keepdim=True).clamp(min=1e-6))
            else:
                parts.append(e[..., i : i + 1])
        return torch.cat(parts, -1)


#: FrameAE's ``circle`` keyword → the position-code part.
POSITION_CODES: dict[bool, type[nn.Module]] = {False: FlatPosition, True: CirclePosition}


# -- velocity codings ------------------------------------------------------------------------------
def _turn(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """The signed angle ``(..., 1)`` from unit 2-vectors ``p`` to ``q`` (``(..., 2)``)."""
    cross = p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
    return torch.atan2(cross, (p * q).sum(-1)).unsqueeze(-1)


def _turn_back(e: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Unit 2-vectors ``e`` (``(..., 2)``) turned back by ``angle`` (``(...)``)."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, y = e[..., 0], e[..., 1]
    return torch.stack([c * x + s * y, c * y - s * x], -1)


def _check_scale(scale: float) -> float:
    if not float(scale) > 0:
        raise ValueError(f"velocity_scale={scale!r} must be > 0")
    return float(scale)


class DifferenceVelocity(nn.Module):
    """``z = [e_t, s · (e_t − e_{t-1})]``: the position and its frame difference
    (``velocity="difference"``), for a code of any size.

    :param dim: position code size ``k``
    :param scale: ``s``, the velocity's scale in the latent (> 0)
    """

    #: Whether the position code must lie on the unit circle.
    needs_circle = False
    #: The latent size, in words (for errors).
    latent_rule = "2 · position_dim"

    def __init__(self, dim: int, scale: float) -> None:
        super().__init__()
        self.dim, self.scale = dim, _check_scale(scale)
        self.size = dim  # latent entries of the velocity

    def forward(self, e_prev: torch.Tensor, e_now: torch.Tensor) -> torch.Tensor:
        """The latent of two consecutive codes.

        :param e_prev: codes of the earlier frame ``(..., k)``
        :param e_now: codes of the current frame ``(..., k)``
        :return: latents ``(..., 2k)``
        """
        return torch.cat([e_now, self.scale * (e_now - e_prev)], -1)

    def split(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The position code and the unscaled velocity of latents.

        :param z: latents ``(..., 2k)``
        :return: ``(e_now (..., k), velocity (..., k))``
        """
        return z[..., : self.dim], z[..., self.dim :] / self.scale

    def earlier(self, e_now: torch.Tensor, velocity: torch.Tensor, steps: int) -> torch.Tensor:
        """The position code ``steps`` frames before ``e_now`` at the unscaled ``velocity``.

        :param e_now: current codes ``(..., k)``
        :param velocity: unscaled velocities ``(..., k)``
        :param steps: frames back
        :return: codes ``(..., k)``
        """
        return e_now - steps * velocity


class AngleVelocity(nn.Module):
    """``z = [e_t, s · ∠(e_{t-1}, e_t)]``: the position on the unit circle and the signed angle
    turned between the frames (``velocity="angle"``), the rotor's angular velocity. A chord
    vector instead turns with the angle, so the dynamics would have to learn that rotation.

    :param dim: position code size; 2 (a code on the circle)
    :param scale: ``s``, the velocity's scale in the latent (> 0)
    """

    #: Whether the position code must lie on the unit circle.
    needs_circle = True
    #: The latent size, in words (for errors).
    latent_rule = "position_dim + 1"

    def __init__(self, dim: int, scale: float) -> None:
        super().__init__()
        self.dim, self.scale = dim, _check_scale(scale)
        self.size = 1

    def forward(self, e_prev: torch.Tensor, e_now: torch.Tensor) -> torch.Tensor:
        """The latent of two consecutive codes on the circle.

        :param e_prev: codes of the earlier frame ``(..., 2)``
        :param e_now: codes of the current frame ``(..., 2)``
        :return: latents ``(..., 3)``
        """
        return torch.cat([e_now, self.scale * _turn(e_prev, e_now)], -1)

    def split(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The position code and the unscaled angle turned per frame.

        :param z: latents ``(..., 3)``
        :return: ``(e_now (..., 2), angle (..., 1))``
        """
        return z[..., : self.dim], z[..., self.dim :] / self.scale

    def earlier(self, e_now: torch.Tensor, velocity: torch.Tensor, steps: int) -> torch.Tensor:
        """The position code ``steps`` frames before ``e_now``: turned back by ``steps`` angles.

        :param e_now: current codes ``(..., 2)``
        :param velocity: unscaled angles per frame ``(..., 1)``
        :param steps: frames back
        :return: codes ``(..., 2)``
        """
        return _turn_back(e_now, steps * velocity[..., 0])


class ConfigurationVelocity(nn.Module):
    """``z = [e_t, s · v]`` with one velocity per configuration coordinate
    (``configuration=``): the frame difference of a linear slot, the signed angle turned by an
    angle slot — the state's own coordinates, whatever the mix.

    :param configuration: ``"linear"`` / ``"angle"`` per configuration coordinate
    :param scale: ``s``, the velocity's scale in the latent (> 0)
    """

    needs_circle = False
    latent_rule = "the configuration's code size + one velocity per coordinate"

    def __init__(self, configuration: Sequence[str], scale: float) -> None:
        super().__init__()
        self.configuration = _check_configuration(configuration)
        self.slots = _slots(self.configuration)
        self.dim = sum(2 if kind == "angle" else 1 for kind in self.configuration)
        self.scale = _check_scale(scale)
        self.size = len(self.configuration)

    def forward(self, e_prev: torch.Tensor, e_now: torch.Tensor) -> torch.Tensor:
        """The latent of two consecutive codes.

        :param e_prev: codes of the earlier frame ``(..., dim)``
        :param e_now: codes of the current frame ``(..., dim)``
        :return: latents ``(..., dim + coordinates)``
        """
        vel = []
        for kind, i in self.slots:
            if kind == "angle":
                vel.append(_turn(e_prev[..., i : i + 2], e_now[..., i : i + 2]))
            else:
                vel.append(e_now[..., i : i + 1] - e_prev[..., i : i + 1])
        return torch.cat([e_now, self.scale * torch.cat(vel, -1)], -1)

    def split(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The position code and the unscaled per-coordinate velocities.

        :param z: latents
        :return: ``(e_now (..., dim), velocity (..., coordinates))``
        """
        return z[..., : self.dim], z[..., self.dim :] / self.scale

    def earlier(self, e_now: torch.Tensor, velocity: torch.Tensor, steps: int) -> torch.Tensor:
        """The code ``steps`` frames back: linear slots moved back, angle slots turned back.

        :param e_now: current codes ``(..., dim)``
        :param velocity: unscaled velocities ``(..., coordinates)``
        :param steps: frames back
        :return: codes ``(..., dim)``
        """
        parts = []
        for j, (kind, i) in enumerate(self.slots):
            v = velocity[..., j]
            if kind == "angle":
                parts.append(_turn_back(e_now[..., i : i + 2], steps * v))
            else:
                parts.append(e_now[..., i : i + 1] - steps * v.unsqueeze(-1))
        return torch.cat(parts, -1)


#: FrameAE's ``velocity`` keyword → the velocity-coding part.
VELOCITY_CODES: dict[str, type[nn.Module]] = {
    "difference": DifferenceVelocity,
    "angle": AngleVelocity,
}
