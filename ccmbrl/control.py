"""Controllability of linear(ised) systems ``z' = A z + B a``: batched, differentiable, stable.

Every function works on any leading batch dimensions, in float32 and float64, and back-propagates,
so the same code serves the training regulariser and the evaluation metrics.

The Gramian here is the finite-horizon one of the paper, ``W = C Cᵀ`` with the controllability
matrix ``C = [B, AB, …, A^{n-1}B]``. Its eigenvalues are the squared singular values of ``C``, so
both criteria are computed from ``C`` and never square its condition number.
"""

from __future__ import annotations

import torch


def _check_pair(A: torch.Tensor, B: torch.Tensor) -> tuple[int, int]:
    if A.dim() < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"A has shape {tuple(A.shape)}: pass square matrices of shape (..., n, n)")
    if B.dim() < 2 or B.shape[-2] != A.shape[-1]:
        raise ValueError(
            f"B has shape {tuple(B.shape)} but A has shape {tuple(A.shape)}: "
            "B must be (..., n, m) with the same n as A"
        )
    if not (torch.is_floating_point(A) and torch.is_floating_point(B)):
        raise TypeError(f"A ({A.dtype}) and B ({B.dtype}) must be floating-point tensors")
    return A.shape[-1], B.shape[-1]


def controllability_matrix(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Controllability matrix ``C = [B, AB, A²B, …, A^{n-1}B]``.

    :param A: state matrices ``(..., n, n)``
    :param B: input matrices ``(..., n, m)``
    :return: ``(..., n, n·m)``
    """
    n, _ = _check_pair(A, B)
    batch = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2])
    A = A.expand(*batch, n, n)
    blocks = [B.expand(*batch, *B.shape[-2:])]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    return torch.cat(blocks, dim=-1)


def gramian(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Controllability Gramian ``W = C Cᵀ`` (symmetric positive semi-definite).

    :param A: state matrices ``(..., n, n)``
    :param B: input matrices ``(..., n, m)``
    :return: ``(..., n, n)``
    """
    C = controllability_matrix(A, B)
    return C @ C.transpose(-1, -2)


def _check_eps(eps: float) -> float:
    eps = float(eps)
    if not eps >= 0.0:
        raise ValueError(f"eps={eps} must be >= 0 (a small floor such as 1e-6)")
    return eps


def log_det_gramian(A: torch.Tensor, B: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``ln det(W + eps·I)``, the paper's criterion, finite with finite gradients when ``eps > 0``.

    With one input (``m = 1``) ``C`` is square and ``ln det W = 2 ln|det C|``; the floor is applied
    on the singular values of ``C`` (``Σ ln(σᵢ² + eps)``, exactly ``ln det(W + eps·I)``), so an
    uncontrollable pair gives a finite value and gradient instead of ``-inf``. With ``m > 1`` a
    Cholesky factor of ``W + eps·I`` is used; where it fails (``W`` so large or so ill-conditioned
    in float32 that ``W + eps·I`` is not numerically positive-definite) the whole batch falls back
    to the singular values of ``C``, the same value computed without the factorisation. ``eps =
    0`` gives the exact value (``-inf`` when the pair is uncontrollable).

    :param A: state matrices ``(..., n, n)``
    :param B: input matrices ``(..., n, m)``
    :param eps: floor added to the Gramian's eigenvalues
    :return: ``(...)``
    """
    eps = _check_eps(eps)
    n, m = _check_pair(A, B)
    C = controllability_matrix(A, B)
    if m == 1 and eps == 0.0:
        return 2.0 * torch.linalg.slogdet(C).logabsdet
    if m == 1 or eps == 0.0:
        # svdvals has stable gradients even for repeated or zero singular values
        s = torch.linalg.svdvals(C)
        return torch.log(s.square() + eps).sum(-1)
    W = C @ C.transpose(-1, -2)
    eye = torch.eye(n, dtype=W.dtype, device=W.device)
    L, failed = torch.linalg.cholesky_ex(W + eps * eye)
    if bool((failed != 0).any()):  # not numerically positive-definite: use the SVD form
        return torch.log(torch.linalg.svdvals(C).square() + eps).sum(-1)
    return 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


def log_min_eig_gramian(A: torch.Tensor, B: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``ln(λ_min(W) + eps)`` with ``λ_min(W) = σ_min(C)²`` (the paper's code's criterion).

    Computed from the singular values of ``C`` rather than an eigen-decomposition of ``W``, which
    would square the condition number; ``eps`` keeps the value and its gradient finite on
    uncontrollable pairs.

    :param A: state matrices ``(..., n, n)``
    :param B: input matrices ``(..., n, m)``
    :param eps: floor added to the smallest eigenvalue (``0`` for the exact value)
    :return: ``(...)``
    """
    eps = _check_eps(eps)
    _check_pair(A, B)
    s_min = torch.linalg.svdvals(controllability_matrix(A, B))[..., -1]
    return torch.log(s_min.square() + eps)


def is_controllable(A: torch.Tensor, B: torch.Tensor, tol: float | None = None) -> torch.Tensor:
    """Kalman rank test: ``rank C = n``.

    :param A: state matrices ``(..., n, n)``
    :param B: input matrices ``(..., n, m)``
    :param tol: singular-value tolerance (default: torch's, relative to the largest)
    :return: bool tensor ``(...)``
    """
    n, _ = _check_pair(A, B)
    rank = torch.linalg.matrix_rank(controllability_matrix(A, B).detach(), atol=tol)
    return rank == n


def latent_log_det(z: torch.Tensor) -> torch.Tensor:
    """``ln det Cov(z)`` of a batch of latents ``(N, n)``: the reference scale of
    :func:`invariant_log_det_gramian`.

    :param z: latents (``N > n``)
    :return: a scalar
    """
    z = torch.as_tensor(z).double()
    if z.dim() != 2 or z.shape[0] <= z.shape[1]:
        raise ValueError(f"latents of shape {tuple(z.shape)} must be (N, n) with N > n")
    return torch.linalg.slogdet(torch.cov(z.T).reshape(z.shape[1], z.shape[1]))[1]


def invariant_log_det_gramian(
    log_det_w: torch.Tensor | float, z: torch.Tensor
) -> torch.Tensor | float:
    """``ln det W − ln det Cov(z)``: the Gramian criterion on a footing no reparametrisation of
    the latent can game.

    Under any invertible linear map of the latent ``z → M z`` the linearisation becomes
    ``(M A M⁻¹, M B)``, so ``W → M W Mᵀ`` and ``ln det W`` grows by ``2 ln|det M|`` — stretching
    the latent raises it for free. ``ln det Cov(z)`` grows by exactly the same amount, so their
    difference is invariant.

    :param log_det_w: ``ln det W`` (e.g. its mean over the latents)
    :param z: the latents it was measured at ``(N, n)``
    :return: the invariant value
    """
    return log_det_w - latent_log_det(z)
