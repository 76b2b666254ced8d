"""Loss plugins for :func:`ccmbrl.training.fit`: extra terms added to a world model's own loss.

A plugin is any callable ``plugin(model, batch, z) -> (loss, info)``: ``batch`` is the training
batch (model-space actions), ``z`` the encoder mean of ``batch["obs"]`` (in the graph) and ``info``
maps log keys to floats. A plugin may also have ``after_step(model)``, which ``fit`` calls after
each optimiser step (state that follows training, such as auto-β, is updated there).
:class:`ControllabilityLoss` is the first one.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any, Literal, Protocol, TypeVar, runtime_checkable

import torch

from ccmbrl._training_inputs import NonFiniteLossError
from ccmbrl.control import log_det_gramian, log_min_eig_gramian
from ccmbrl.models.base import WorldModel

__all__ = [
    "CRITERIA",
    "PLUGINS",
    "ControllabilityLoss",
    "LossPlugin",
    "SerialisablePlugin",
    "check_beta",
    "plugin_from_spec",
    "plugin_spec",
    "register_plugin",
]

CRITERIA = ("log_det", "log_min_eig")

#: Keys :class:`ControllabilityLoss` logs on every batch.
_CRITERION_KEYS = {
    "log_det": "controllability/log_det_W",
    "log_min_eig": "controllability/log_min_eig_W",
}


def _real(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}={value!r} must be a number")
    return float(value)


def check_beta(value: object, *, allow_auto: bool = False) -> float | Literal["auto"]:
    """The one check of a controllability weight β, for every entry point that takes one.

    :param value: any real number (``0.5``, ``1``, ``np.float32(0.5)``; not ``bool``), finite and
        ``>= 0``; or ``"auto"`` where the caller allows it
    :param allow_auto: accept ``"auto"`` (dual ascent, :class:`ControllabilityLoss`)
    :return: β as a float, or ``"auto"``
    """
    auto = " or 'auto'" if allow_auto else ""
    if isinstance(value, str):
        if allow_auto and value == "auto":
            return "auto"
        raise ValueError(f"beta={value!r} is not a number: pass a float >= 0{auto}")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"beta={value!r} must be a float >= 0{auto}")
    beta = float(value)
    if not 0.0 <= beta < math.inf:
        raise ValueError(
            f"beta={value!r} must be a finite number >= 0 (β = 0 is the unconstrained "
            f"baseline; the paper's values lie in [0, 5]){auto}"
        )
    return beta


class LossPlugin(Protocol):
    """What :func:`~ccmbrl.training.fit` calls after the model's own loss on every batch (and,
    optionally, ``after_step(model)`` after each optimiser step)."""

    def __call__(
        self, model: WorldModel, batch: Mapping[str, torch.Tensor], z: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """:return: ``(scalar loss to add, info of floats to log)``"""
        ...


class ControllabilityLoss:
    """``−β · mean ln det W(z, a)`` (or ``ln λ_min W``): the paper's controllability regulariser.

    ``W = C Cᵀ`` is the controllability Gramian of the model's linearisation ``(A, B)`` at the
    batch's encoder means ``z`` and actions ``a``. Both criteria are logged every step, whichever
    one is trained on.

    With β = 0 (a fixed β, not ``"auto"``) the plugin is only a diagnostic: no graph is built, the
    criteria are measured on every ``log_every``-th training batch (the batches between log the
    last measured figure; in eval mode, as in :func:`ccmbrl.training.evaluate`, every batch is
    measured), and a measurement that fails (a linear-algebra error, a NaN) logs NaN instead of
    stopping training. With β > 0 the term is part of the loss, so such a failure raises
    :class:`~ccmbrl.training.NonFiniteLossError` naming β.

    With ``beta="auto"`` β follows dual ascent on the constraint ``mean ln det W ≥ target``:
    after each optimiser step (:meth:`after_step`, called by ``fit``)
    ``β ← clip(β + beta_lr·(target − mean ln det W), 0, beta_max)``, with the criterion of the
    step's batch.

    :param beta: weight β ≥ 0, or ``"auto"`` (then ``target`` is required)
    :param criterion: ``"log_det"`` (the paper: ``ln det W``) or ``"log_min_eig"`` (the paper's
        code: ``ln λ_min(W)``)
    :param jacobian: ``None`` to use ``model.linearize`` (for E2C, its ``jacobian`` setting), or
        ``"autograd"`` for the true Jacobians of ``model.transition`` whatever the model does
    :param eps: floor added to the Gramian's eigenvalues, keeping both criteria finite
    :param target: constraint level for ``beta="auto"`` (on the trained criterion)
    :param beta_lr: dual step size η for ``beta="auto"``
    :param beta_init: starting β for ``beta="auto"``
    :param beta_max: upper bound on β for ``beta="auto"``
    :param log_every: β = 0 only: measure the criteria on every ``log_every``-th training batch
        (1: every batch)
    """

    def __init__(
        self,
        beta: float | str = 0.5,
        criterion: str = "log_det",
        jacobian: str | None = None,
        eps: float = 1e-6,
        target: float | None = None,
        beta_lr: float = 0.01,
        beta_init: float = 0.0,
        beta_max: float = 100.0,
        log_every: int = 10,
    ) -> None:
        if criterion not in CRITERIA:
            raise ValueError(f"criterion={criterion!r} is unknown: choose one of {CRITERIA}")
        if jacobian not in (None, "autograd"):
            raise ValueError(
                f"jacobian={jacobian!r} is unknown: pass None (the model's linearize) or 'autograd'"
            )
        if not 0.0 <= _real(eps, "eps") < math.inf:
            raise ValueError(
                f"eps={eps!r} must be a finite number >= 0 (a small floor such as 1e-6)"
            )
        if target is not None and not math.isfinite(_real(target, "target")):
            raise ValueError(
                f"target={target!r} must be a finite level of the criterion, e.g. target=0.0"
            )
        for name, value in (("beta_lr", beta_lr), ("beta_init", beta_init), ("beta_max", beta_max)):
            if not math.isfinite(_real(value, name)):
                raise ValueError(f"{name}={value!r} must be a finite number")
        if isinstance(log_every, bool) or not isinstance(log_every, numbers.Integral):
            raise TypeError(f"log_every={log_every!r} must be a whole number >= 1, e.g. 10")
        if log_every < 1:
            raise ValueError(f"log_every={log_every!r} must be >= 1 (1: measure every batch)")
        checked = check_beta(beta, allow_auto=True)
        self.auto = checked == "auto"
        if self.auto:
            if target is None:
                raise ValueError("beta='auto' needs target=<the mean criterion to reach>, e.g. 0.0")
            if not (float(beta_lr) > 0.0 and 0.0 <= float(beta_init) <= float(beta_max)):
                raise ValueError(
                    f"beta_lr={beta_lr} must be > 0 and 0 <= beta_init={beta_init} <= "
                    f"beta_max={beta_max}"
                )
            checked = float(beta_init)
        self.beta = float(checked)
        self.criterion, self.jacobian, self.eps = criterion, jacobian, float(eps)
        self.target = None if target is None else float(target)
        self.beta_lr, self.beta_max = float(beta_lr), float(beta_max)
        self.beta_init = float(beta_init)
        self.log_every = int(log_every)
        self._last: float | None = None  # the trained criterion of the last batch (auto-β)
        self._calls = 0  # training batches seen by the β = 0 diagnostic
        self._logged_log_det = math.nan  # its last measured figures
        self._logged_log_min_eig = math.nan

    def config(self) -> dict[str, Any]:
        """The constructor arguments that rebuild this plugin (JSON values): what a checkpoint
        stores, and what ``resume`` must find unchanged.

        :return: ``ControllabilityLoss(**config)`` keyword arguments
        """
        return {
            "beta": "auto" if self.auto else self.beta,
            "criterion": self.criterion,
            "jacobian": self.jacobian,
            "eps": self.eps,
            "target": self.target,
            "beta_lr": self.beta_lr,
            "beta_init": self.beta_init,
            "beta_max": self.beta_max,
            "log_every": self.log_every,
        }

    def linearize(self, model: WorldModel, z: torch.Tensor, a: torch.Tensor):
        """``(A, B)`` from the configured Jacobian source."""
        if self.jacobian == "autograd":
            return WorldModel.linearize(model, z, a)
        return model.linearize(z, a)

    def __call__(
        self, model: WorldModel, batch: Mapping[str, torch.Tensor], z: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The regulariser on one batch.

        :param model: the world model being trained
        :param batch: the batch (its ``action`` in model space)
        :param z: encoder means of ``batch["obs"]`` ``(B, n)``
        :return: ``(−β·mean criterion, info)``
        """
        a = torch.as_tensor(batch["action"], dtype=z.dtype, device=z.device)
        info: dict[str, float] = {"controllability/beta": self.beta}
        if self.beta == 0.0 and not self.auto:
            info.update(self._diagnostic(model, z, a))
            return z.new_zeros(()), info
        try:
            A, B = self.linearize(model, z, a)
            value = self._criterion(self.criterion, A, B).mean()
            other_name = "log_min_eig" if self.criterion == "log_det" else "log_det"
            with torch.no_grad():
                other = self._criterion(other_name, A, B).mean()
        except (torch.linalg.LinAlgError, RuntimeError) as err:
            raise NonFiniteLossError(
                f"the controllability term (beta={self.beta:g}, criterion={self.criterion!r}) "
                f"could not be computed ({type(err).__name__}: {_first_line(err)}): the model's "
                "linearisation holds NaN/inf or is degenerate; lower beta or lr, or pass "
                "max_grad_norm to fit"
            ) from None
        if not math.isfinite(value.item()):
            raise NonFiniteLossError(
                f"the controllability term (beta={self.beta:g}, criterion={self.criterion!r}) is "
                f"{value.item()}: lower beta or lr, or pass max_grad_norm to fit"
            )
        info[_CRITERION_KEYS[self.criterion]] = value.item()
        info[_CRITERION_KEYS[other_name]] = other.item()
        self._last = value.item()
        return -self.beta * value, info

    def _criterion(self, name: str, A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
        fn = log_det_gramian if name == "log_det" else log_min_eig_gramian
        return fn(A, B, eps=self.eps)

    def _diagnostic(self, model: WorldModel, z: torch.Tensor, a: torch.Tensor) -> dict[str, float]:
        """β = 0: both criteria without a graph, on every ``log_every``-th training batch; NaN
        where they cannot be computed (a diagnostic never stops training)."""
        measure = not model.training or self._calls % self.log_every == 0
        if model.training:
            self._calls += 1
        if measure:
            try:
                with torch.no_grad():
                    A, B = self.linearize(model, z.detach(), a)
                    figures = [self._criterion(c, A, B).mean().item() for c in CRITERIA]
            except (torch.linalg.LinAlgError, RuntimeError):
                figures = [math.nan, math.nan]
            figures = [f if math.isfinite(f) else math.nan for f in figures]
            self._logged_log_det, self._logged_log_min_eig = figures
        return {
            _CRITERION_KEYS["log_det"]: self._logged_log_det,
            _CRITERION_KEYS["log_min_eig"]: self._logged_log_min_eig,
        }

    def after_step(self, model: WorldModel) -> None:
        """Auto-β's dual ascent on ``mean criterion ≥ target`` with the last batch's criterion,
        for the next step (a fixed β does nothing).

        :param model: the model being trained (unused)
        """
        if self.auto and self._last is not None:
            step = self.beta_lr * (self.target - self._last)
            self.beta = min(max(self.beta + step, 0.0), self.beta_max)
            self._last = None

    def __repr__(self) -> str:
        beta = f"'auto' (now {self.beta:.4g}, target {self.target})" if self.auto else self.beta
        return (
            f"ControllabilityLoss(beta={beta}, criterion={self.criterion!r}, "
            f"jacobian={self.jacobian!r}, eps={self.eps})"
        )


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


# -- plugins that serialise themselves -------------------------------------------------------------
@runtime_checkable
class SerialisablePlugin(Protocol):
    """A loss plugin a saved agent can hold: :meth:`config` gives JSON values that rebuild it.

    The plugin's class rebuilds it with ``from_config(config)`` when it has that classmethod,
    else with ``cls(**config)``; the class must be registered (:func:`register_plugin`) so that a
    file can name it without naming code to import.
    """

    def config(self) -> dict[str, Any]:
        """:return: JSON values that rebuild the plugin"""
        ...


#: Plugin classes a saved agent may name, by name.
PLUGINS: dict[str, type] = {}

_P = TypeVar("_P", bound=type)


def register_plugin(cls: _P, name: str | None = None) -> _P:
    """Let saved agents hold plugins of ``cls`` (usable as a class decorator).

    :param cls: a plugin class with a ``config()`` method (see :class:`SerialisablePlugin`)
    :param name: the name files store (default: the class name)
    :return: ``cls``
    """
    if not (isinstance(cls, type) and callable(getattr(cls, "config", None))):
        raise TypeError(
            f"{cls!r} is not a plugin class with a config() method: give it "
            "config() -> dict of JSON values (and from_config, or a constructor taking them)"
        )
    key = cls.__name__ if name is None else name
    if PLUGINS.get(key, cls) is not cls:
        raise ValueError(
            f"plugin name {key!r} is taken by {PLUGINS[key]!r}: register {cls.__name__} with "
            "another name, register_plugin(cls, name=...)"
        )
    PLUGINS[key] = cls
    return cls


def plugin_spec(plugin: Any) -> dict[str, Any] | None:
    """``{"type": name, "config": config}`` of a plugin of a registered class, else ``None``.

    :param plugin: a loss plugin
    :return: its registered name and ``config()``, or ``None`` (unregistered, or no dict config)
    """
    name = next((k for k, v in PLUGINS.items() if v is type(plugin)), None)
    if name is None or not isinstance(plugin, SerialisablePlugin):
        return None
    config = plugin.config()
    return {"type": name, "config": config} if isinstance(config, dict) else None


def plugin_from_spec(spec: Any) -> Any:
    """The plugin a :func:`plugin_spec` form describes (or the older flat form, whose config keys
    stand beside ``"type"``).

    :param spec: ``{"type": name, "config": {...}}``
    :return: the plugin
    """
    if not isinstance(spec, dict):
        raise ValueError(f"a plugin form must be an object, not {spec!r}")
    spec = dict(spec)
    name = spec.pop("type", None)
    config = spec["config"] if set(spec) == {"config"} else spec
    if name not in PLUGINS:
        raise ValueError(
            f"unknown plugin type {name!r} (registered: {sorted(PLUGINS)}): import its module "
            "and ccmbrl.losses.register_plugin(cls) before loading, or pass plugins=[...] to "
            "MPCAgent.load"
        )
    if not isinstance(config, dict):
        raise ValueError(f"plugin {name!r} has config={config!r}, not an object")
    cls = PLUGINS[name]
    from_config = getattr(cls, "from_config", None)
    return from_config(config) if callable(from_config) else cls(**config)


register_plugin(ControllabilityLoss)
