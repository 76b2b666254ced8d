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
from typing import Protocol

import torch

from ccmbrl.control import log_det_gramian, log_min_eig_gramian
from ccmbrl.models.base import WorldModel

CRITERIA = ("log_det", "log_min_eig")


def _real(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}={value!r} must be a number")
    return float(value)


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
        self.auto = isinstance(beta, str)
        if self.auto:
            if beta != "auto":
                raise ValueError(f"beta={beta!r} is not a number: pass a float >= 0 or 'auto'")
            if target is None:
                raise ValueError("beta='auto' needs target=<the mean criterion to reach>, e.g. 0.0")
            if not (float(beta_lr) > 0.0 and 0.0 <= float(beta_init) <= float(beta_max)):
                raise ValueError(
                    f"beta_lr={beta_lr} must be > 0 and 0 <= beta_init={beta_init} <= "
                    f"beta_max={beta_max}"
                )
            beta = float(beta_init)
        elif isinstance(beta, bool) or not isinstance(beta, numbers.Real):
            raise TypeError(f"beta={beta!r} must be a float >= 0 or 'auto'")
        if not 0.0 <= float(beta) < math.inf:
            raise ValueError(
                f"beta={beta!r} must be a finite number >= 0 (β = 0 is the unconstrained "
                "baseline; the paper's values lie in [0, 5]), or 'auto'"
            )
        self.beta = float(beta)
        self.criterion, self.jacobian, self.eps = criterion, jacobian, float(eps)
        self.target = None if target is None else float(target)
        self.beta_lr, self.beta_max = float(beta_lr), float(beta_max)
        self._last: float | None = None  # the trained criterion of the last batch (auto-β)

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
            # β = 0: log the criteria without building a graph through them
            with torch.no_grad():
                A, B = self.linearize(model, z.detach(), a)
                info.update(self._logged(A, B))
            return z.new_zeros(()), info
        A, B = self.linearize(model, z, a)
        if self.criterion == "log_det":
            value = log_det_gramian(A, B, eps=self.eps).mean()
            with torch.no_grad():
                other = log_min_eig_gramian(A, B, eps=self.eps).mean()
            info["controllability/log_det_W"] = value.item()
            info["controllability/log_min_eig_W"] = other.item()
        else:
            value = log_min_eig_gramian(A, B, eps=self.eps).mean()
            with torch.no_grad():
                other = log_det_gramian(A, B, eps=self.eps).mean()
            info["controllability/log_min_eig_W"] = value.item()
            info["controllability/log_det_W"] = other.item()
        self._last = value.item()
        return -self.beta * value, info

    def after_step(self, model: WorldModel) -> None:
        """Auto-β's dual ascent on ``mean criterion ≥ target`` with the last batch's criterion,
        for the next step (a fixed β does nothing).

        :param model: the model being trained (unused)
        """
        if self.auto and self._last is not None:
            step = self.beta_lr * (self.target - self._last)
            self.beta = min(max(self.beta + step, 0.0), self.beta_max)
            self._last = None

    def _logged(self, A: torch.Tensor, B: torch.Tensor) -> dict[str, float]:
        return {
            "controllability/log_det_W": log_det_gramian(A, B, eps=self.eps).mean().item(),
            "controllability/log_min_eig_W": log_min_eig_gramian(A, B, eps=self.eps).mean().item(),
        }

    def __repr__(self) -> str:
        beta = f"'auto' (now {self.beta:.4g}, target {self.target})" if self.auto else self.beta
        return (
            f"ControllabilityLoss(beta={beta}, criterion={self.criterion!r}, "
            f"jacobian={self.jacobian!r}, eps={self.eps})"
        )
