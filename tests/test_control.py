"""ccmbrl.control: against numpy, gradcheck in float64, (un)controllable pairs."""

import numpy as np
import pytest
import torch

from ccmbrl.control import (
    controllability_matrix,
    gramian,
    is_controllable,
    log_det_gramian,
    log_min_eig_gramian,
)


def _np_ctrb(A, B):
    n = A.shape[0]
    return np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])


@pytest.mark.parametrize("n,m", [(1, 1), (2, 1), (3, 2), (4, 1), (4, 3)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_against_numpy_on_random_systems(n, m, dtype):
    rng = np.random.default_rng(n * 10 + m)
    A = rng.normal(size=(5, n, n)) * 0.7
    B = rng.normal(size=(5, n, m))
    C = controllability_matrix(torch.tensor(A, dtype=dtype), torch.tensor(B, dtype=dtype))
    assert C.shape == (5, n, n * m) and C.dtype == dtype
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-9)
    for i in range(5):
        Ci = _np_ctrb(A[i], B[i])
        np.testing.assert_allclose(C[i].numpy(), Ci, **tol)
        W = Ci @ Ci.T
        W_t = gramian(torch.tensor(A[i], dtype=dtype), torch.tensor(B[i], dtype=dtype))
        np.testing.assert_allclose(W_t.numpy(), W, **tol)
        sign, logdet = np.linalg.slogdet(W)
        assert sign > 0
        got = log_det_gramian(
            torch.tensor(A[i], dtype=dtype), torch.tensor(B[i], dtype=dtype), eps=0
        )
        np.testing.assert_allclose(
            got.item(), logdet, rtol=1e-3 if dtype == torch.float32 else 1e-8
        )
        lam_min = np.linalg.eigvalsh(W)[0]
        got = log_min_eig_gramian(
            torch.tensor(A[i], dtype=dtype), torch.tensor(B[i], dtype=dtype), eps=0
        )
        np.testing.assert_allclose(
            got.item(), np.log(lam_min), rtol=1e-3 if dtype == torch.float32 else 1e-7
        )


@pytest.mark.parametrize("m", [1, 2])
def test_eps_is_a_floor_on_the_eigenvalues(m):
    torch.manual_seed(0)
    A, B = torch.randn(4, 3, 3, dtype=torch.float64), torch.randn(4, 3, m, dtype=torch.float64)
    eps = 1e-3
    W = gramian(A, B)
    expected = torch.logdet(W + eps * torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(log_det_gramian(A, B, eps=eps), expected)
    lam = torch.linalg.eigvalsh(W)[..., 0]
    torch.testing.assert_close(log_min_eig_gramian(A, B, eps=eps), torch.log(lam + eps))


def test_batched_over_several_leading_dims_and_broadcast():
    A = torch.randn(2, 3, 4, 4)
    B = torch.randn(4, 2)  # broadcast over A's batch
    assert controllability_matrix(A, B).shape == (2, 3, 4, 8)
    assert log_det_gramian(A, B).shape == (2, 3)
    assert log_min_eig_gramian(A, B).shape == (2, 3)


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("fn", [log_det_gramian, log_min_eig_gramian])
def test_gradcheck_float64(fn, m):
    torch.manual_seed(1)
    A = (0.5 * torch.randn(2, 3, 3, dtype=torch.float64)).requires_grad_()
    B = torch.randn(2, 3, m, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: fn(a, b, eps=1e-6), (A, B))


def test_known_controllable_pairs():
    # double integrator: controllable from the force input
    A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float64)
    B = torch.tensor([[0.0], [0.1]], dtype=torch.float64)
    assert bool(is_controllable(A, B))
    C = controllability_matrix(A, B)
    torch.testing.assert_close(C, torch.tensor([[0.0, 0.01], [0.1, 0.1]], dtype=torch.float64))
    # det C = -0.001, so ln det W = 2 ln 0.001
    torch.testing.assert_close(
        log_det_gramian(A, B, eps=0), torch.tensor(2 * np.log(1e-3), dtype=torch.float64)
    )


@pytest.mark.parametrize("fn", [log_det_gramian, log_min_eig_gramian])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_uncontrollable_pairs_stay_finite_with_finite_gradients(fn, dtype):
    # input only reaches the first state and A is diagonal: the second state is uncontrollable
    pairs = [
        (torch.diag(torch.tensor([0.9, 0.5])), torch.tensor([[1.0], [0.0]])),
        (torch.eye(2), torch.tensor([[1.0], [1.0]])),  # repeated eigenvalue, rank-1 C
        (torch.zeros(2, 2), torch.zeros(2, 1)),  # nothing at all
        (torch.eye(3), torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])),  # m > 1
    ]
    for A, B in pairs:
        A = A.to(dtype).requires_grad_()
        B = B.to(dtype).requires_grad_()
        assert not bool(is_controllable(A.detach(), B.detach()))
        value = fn(A, B, eps=1e-6)
        assert torch.isfinite(value)
        assert value.item() < np.log(1e-6) + 5.0  # near the floor, far below a controllable pair
        value.backward()
        assert torch.isfinite(A.grad).all() and torch.isfinite(B.grad).all()
    # without the floor the exact value is -inf for the m = 1 determinant
    A, B = pairs[0]
    assert torch.isneginf(log_det_gramian(A.to(dtype), B.to(dtype), eps=0))


def test_min_eig_lower_bounds_mean_log_det():
    torch.manual_seed(2)
    A, B = torch.randn(50, 3, 3), torch.randn(50, 3, 1)
    # n · ln λ_min <= ln det W
    assert (3 * log_min_eig_gramian(A, B, eps=0) <= log_det_gramian(A, B, eps=0) + 1e-3).all()


def test_bad_input():
    with pytest.raises(ValueError, match="square"):
        controllability_matrix(torch.randn(2, 3), torch.randn(2, 1))
    with pytest.raises(ValueError, match="same n"):
        controllability_matrix(torch.randn(2, 2), torch.randn(3, 1))
    with pytest.raises(TypeError, match="floating"):
        controllability_matrix(torch.eye(2, dtype=torch.long), torch.ones(2, 1, dtype=torch.long))
    with pytest.raises(ValueError, match="eps"):
        log_det_gramian(torch.eye(2), torch.ones(2, 1), eps=-1.0)


def test_invariant_log_det_is_unchanged_by_stretching_the_latent():
    from ccmbrl.control import invariant_log_det_gramian

    torch.manual_seed(0)
    A = torch.randn(3, 3, dtype=torch.float64) * 0.5
    B = torch.randn(3, 1, dtype=torch.float64)
    z = torch.randn(200, 3, dtype=torch.float64)
    M = torch.tensor([[3.0, 0.2, 0.0], [0.0, 0.5, 0.1], [0.0, 0.0, 7.0]], dtype=torch.float64)
    before = log_det_gramian(A, B, eps=0.0)
    after = log_det_gramian(M @ A @ torch.linalg.inv(M), M @ B, eps=0.0)
    assert float(after - before) > 1.0  # stretching raises ln det W ...
    inv0 = invariant_log_det_gramian(before, z)
    inv1 = invariant_log_det_gramian(after, z @ M.T)
    torch.testing.assert_close(inv0, inv1)  # ... but not the invariant value
