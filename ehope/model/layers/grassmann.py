"""Grassmann-manifold primitives for the hypergraph network (paper §3.2).

A point of Gr(k, R^n) is stored as an orthonormal basis U ∈ R^{n×k} (UᵀU = I); two bases
span the same point when U' = U·R for an orthogonal R. Everything here works on batches
``(..., n, k)``.

Retraction. The paper retracts with a QR decomposition. Householder QR (``qr_retraction``)
is used for the first orthonormalisation of a raw, possibly ill-conditioned map of the
features. Inside the message-passing rounds the update is Ū = U + η·Ψ with Ψ in the
tangent space at U (UᵀΨ = 0), so ŪᵀŪ = I + η²ΨᵀΨ has every eigenvalue ≥ 1: Cholesky-QR
(``cholesky_qr``: R = chol(ŪᵀŪ), Q = Ū R⁻¹) is then numerically safe and returns exactly
the Q factor of QR with a positive diagonal of R, i.e. the same basis as Householder QR with
the sign fix (tested in tests/test_ghn.py; which one is faster is measured by
``ehope bench scaling``). The first orthonormalisation of the embedding is one Cholesky-QR
pass plus one Newton–Schulz step (``cholesky_qr_polished_rows``): same span, orthonormal to
working precision, and two matmuls instead of CholeskyQR2's second LAPACK pass.
"""
from __future__ import annotations

import torch


def qr_retraction(x: torch.Tensor) -> torch.Tensor:
    """Householder QR with the sign fix: the unique Q with diag(R) > 0 (for full-rank x)."""
    q, r = torch.linalg.qr(x, mode="reduced")
    # sign(0) would zero a column; treat it as +1 so Q stays orthonormal.
    sign = torch.where(torch.diagonal(r, dim1=-2, dim2=-1) < 0, -1.0, 1.0).to(x.dtype)
    return q * sign.unsqueeze(-2)


def cholesky_qr(x: torch.Tensor) -> torch.Tensor:
    """Q factor of x = QR with diag(R) > 0 via R = chol(xᵀx). Safe when xᵀx is well conditioned.

    Falls back to Householder QR when the Cholesky factorisation fails anywhere in the
    batch, so the result is always an orthonormal basis of span(x).
    """
    return cholesky_qr_rows(x.transpose(-2, -1)).transpose(-2, -1)


def qr_rows(xt: torch.Tensor) -> torch.Tensor:
    """``qr_retraction`` for bases stored as rows: xt = xᵀ (..., k, n) → Qᵀ."""
    return qr_retraction(xt.transpose(-2, -1)).transpose(-2, -1)


def cholesky_qr_rows(xt: torch.Tensor, out: torch.Tensor | None = None, gram_out: torch.Tensor | None = None) -> torch.Tensor:
    """``cholesky_qr`` for bases stored as rows: xt = xᵀ (..., k, n) → Qᵀ = L⁻¹xᵀ, where
    xᵀx = LLᵀ (L = Rᵀ lower, positive diagonal). ``out`` (row-contiguous, no autograd)
    receives the result, e.g. a slice of a preallocated output, or xt itself (the solve
    then runs in place, with no copy of xt); ``gram_out`` (3-D, no autograd) is scratch
    for the Gram matrices."""
    gram = xt @ xt.transpose(-2, -1) if gram_out is None else torch.bmm(xt, xt.transpose(-2, -1), out=gram_out)
    lower, info = torch.linalg.cholesky_ex(gram)
    if bool((info != 0).any()):
        q = qr_rows(xt)
        return q if out is None else out.copy_(q)
    # Solved as Q = x R⁻¹ on the column view of the same memory: LAPACK wants column-major
    # operands, so this form needs no transposing copies and returns row-contiguous Qᵀ.
    if out is not None:
        torch.linalg.solve_triangular(lower.transpose(-2, -1), xt.transpose(-2, -1), upper=True, left=False,
                                      out=out.transpose(-2, -1))
        return out
    return torch.linalg.solve_triangular(lower.transpose(-2, -1), xt.transpose(-2, -1), upper=True, left=False).transpose(-2, -1)


def cholesky_qr2_rows(xt: torch.Tensor) -> torch.Tensor:
    """Two Cholesky-QR passes (CholeskyQR2, Fukaya et al. 2014): orthonormal to working
    precision for condition numbers up to ~1/√ε, the same Q as QR with diag(R) > 0."""
    return cholesky_qr_rows(cholesky_qr_rows(xt))


def _no_scratch(name, shape, like):
    return None


def polish_rows(qt: torch.Tensor, tol: float = 1e-3, ws=_no_scratch, out: torch.Tensor | None = None) -> torch.Tensor | None:
    """One Newton–Schulz (polar) step for nearly orthonormal rows qt = Qᵀ (..., k, n):
    Q ← Q(3I − QᵀQ)/2, i.e. Qᵀ ← 1.5·Qᵀ − 0.5·(QᵀQ)Qᵀ, two batched matmuls and no LAPACK.

    Q is multiplied on the right by a polynomial in QᵀQ, so the span is exactly that of Q
    (invertible while ‖QᵀQ − I‖ < 1). Each singular value σ (σ² = 1 + δ) maps to
    σ(3 − σ²)/2, whose square is 1 − 3δ²/4 + δ³/4: an error δ ≤ ``tol`` = 1e-3 leaves ≤ 1e-6
    (plus rounding). Returns None when some basis is further from orthonormal than ``tol``
    (the caller then does a full Cholesky-QR pass instead). ``ws(name, shape, like)``
    may supply scratch tensors and ``out`` the output (no autograd, not aliasing qt)."""
    k = qt.shape[-2]
    gram = torch.matmul(qt, qt.transpose(-2, -1), out=ws("polish_gram", qt.shape[:-1] + (k,), qt))
    eye = torch.eye(k, dtype=qt.dtype, device=qt.device)
    err = torch.linalg.vector_norm((gram - eye).reshape(-1, k * k), dim=1)
    if err.numel() and not bool(err.max() <= tol):
        return None
    return torch.baddbmm(qt, gram, qt, beta=1.5, alpha=-0.5, out=out)


def cholesky_qr_polished_rows(xt: torch.Tensor, ws=_no_scratch, out: torch.Tensor | None = None,
                              overwrite_input: bool = False) -> tuple[torch.Tensor, bool]:
    """First orthonormalisation: one Cholesky-QR pass, then one Newton–Schulz step
    (``polish_rows``) in place of CholeskyQR2's second Cholesky-QR pass; falls back to
    the second pass where the first leaves an error above the polish tolerance. The
    result is an orthonormal basis of span(x) (the first pass is x R⁻¹, the step a
    right-multiplication by an invertible k × k matrix); it differs from Householder QR's
    Q by a rotation of the order of the first-pass error, which no basis-invariant
    consumer (φ, ψ, the Grassmann test, the read-out) can see. Returns (Qᵀ, polished?);
    ``out`` (no autograd) receives Qᵀ; ``overwrite_input`` (no autograd) lets the first
    pass solve in place in xt (a scratch of the caller's), saving a copy."""
    k = xt.shape[-2]
    first = xt if overwrite_input else ws("cholqr", tuple(xt.shape), xt)
    q = cholesky_qr_rows(xt, out=first, gram_out=ws("cholqr_gram", xt.shape[:-1] + (k,), xt))
    polished = polish_rows(q, ws=ws, out=out)
    if polished is None:
        return cholesky_qr_rows(q, out=out), False
    return polished, True


def polish_flops(n: int, k: int) -> int:
    """``polish_rows``: Gram 2nk², the error check 2k² (subtract, square-sum), 2nk² + 2nk
    for 1.5·Qᵀ − 0.5·G·Qᵀ."""
    return 4 * n * k * k + 2 * k * k + 2 * n * k


def orthonormality_error(u: torch.Tensor) -> torch.Tensor:
    """max over the batch of ‖UᵀU − I‖_F."""
    k = u.shape[-1]
    eye = torch.eye(k, dtype=u.dtype, device=u.device)
    err = torch.linalg.matrix_norm(u.transpose(-2, -1) @ u - eye)
    return err.max() if err.numel() else torch.zeros((), dtype=u.dtype, device=u.device)


def subspace_overlap(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """‖UᵀV‖²_F / k ∈ [0, 1]: 1 for the same subspace, k/n on average for random ones.

    The normalised projection distance is d_p(U, V)² = 1 − overlap
    (d_p = ‖UUᵀ − VVᵀ‖_F / √(2k)).
    """
    k = u.shape[-1]
    return torch.linalg.matrix_norm(u.transpose(-2, -1) @ v).square() / k


def projection_distance(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Normalised projection (chordal) distance √(1 − ‖UᵀV‖²_F / k) ∈ [0, 1]."""
    return (1.0 - subspace_overlap(u, v)).clamp_min(0.0).sqrt()


def householder_qr_flops(n: int, k: int) -> int:
    """Householder QR of an n×k matrix with the explicit thin Q (Golub & Van Loan 5.2):
    2nk² − (2/3)k³ for R plus the same again to accumulate Q, i.e. 4nk² − (4/3)k³."""
    return 4 * n * k * k - (4 * k ** 3) // 3


def cholesky_qr_flops(n: int, k: int) -> int:
    """Gram xᵀx (2nk², as the batched matmul computes it), Cholesky (k³/3), and the
    triangular solve Q = x R⁻¹ (nk²)."""
    return 2 * n * k * k + k ** 3 // 3 + n * k * k
