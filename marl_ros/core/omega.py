"""The relationship matrix Omega between sub-actions (paper Eq. 11) and its inverse.

    Omega = (Theta^T Theta)^(1/2) / tr((Theta^T Theta)^(1/2))                    (Eq. 11)

computed from one symmetric eigendecomposition `Theta^T Theta + eps I = V diag(s) V^T`:

- `eps * I` (default `DEFAULT_EPS` = 1e-8, in the units of Theta^2) makes Eq. 11 defined at
  Theta = 0 (where it gives I/N, "unrelated") and well conditioned when Theta is rank deficient.
  Eq. 11 with this eps is the exact minimizer over {Omega PD, tr(Omega) = 1} of
  `tr(Theta Omega^-1 Theta^T) + eps tr(Omega^-1)` (the smoothing of Argyriou et al.), which is the
  objective the LSPI alternation decreases.
- The eigenvalues of Omega are kept at or above `floor` (default `DEFAULT_FLOOR` = 1e-6) so that
  `Omega^-1 = V diag(1/w) V^T` is bounded by 1/floor. The floor is applied as the constraint
  `Omega >= floor I` of the same minimization (eigenvalues below it are raised to it and the
  rest rescaled so that the trace stays exactly 1), so the Omega-step stays an exact minimizer.
- Theta is divided by its largest absolute entry before forming the Gram matrix (Omega is
  invariant to the scale of Theta; eps is rescaled accordingly), so entries from 1e-150 to
  1e150 neither underflow nor overflow.

The result is always symmetric, positive definite, of trace 1 and finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dsyev

DEFAULT_EPS = 1e-8
DEFAULT_FLOOR = 1e-6
_EPS_CAP = 1e300  # above this the eps term swamps Theta^T Theta: Omega = I/N
# Largest Gram eigenvalue for which the unscaled fast path is accurate (no under- or overflow).
SAFE_LOW, SAFE_HIGH = 1e-200, 1e200


@dataclass(frozen=True)
class Relationship:
    """Omega in eigen form: `Omega = V diag(w) V^T`, `Omega^-1 = V diag(1/w) V^T`."""

    vectors: np.ndarray  # V, (N, N) orthonormal columns
    weights: np.ndarray  # w, (N,) eigenvalues of Omega, each >= floor, summing to 1

    @property
    def omega(self) -> np.ndarray:
        """Omega = V diag(w) V^T (N x N, symmetrized)."""
        v = self.vectors
        return _symmetric((v * self.weights) @ v.T)

    @property
    def omega_inv(self) -> np.ndarray:
        """Omega^-1 = V diag(1/w) V^T (N x N, symmetrized)."""
        v = self.vectors
        return _symmetric((v / self.weights) @ v.T)

    def spectral(self, values: np.ndarray) -> np.ndarray:
        """`V diag(values) V^T`: any function of Omega given by its values on the eigenvalues."""
        v = self.vectors
        return _symmetric((v * values) @ v.T)


def _symmetric(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + m.T)


def identity_relationship(n: int) -> Relationship:
    """Omega = I/N: the sub-actions unrelated (the paper's initial value)."""
    return Relationship(np.eye(n), np.full(n, 1.0 / n))


def floored_weights(root: np.ndarray, floor: float) -> np.ndarray:
    """Eigenvalues `w` of the trace-1 Omega proportional to `root` (square roots of the Gram
    eigenvalues, all > 0), raised where needed so that every `w >= floor` while the sum stays 1.

    This is the minimizer of sum_k root_k^2 / w_k over {sum w = 1, w >= floor}: w_k =
    max(floor, root_k / c) with c chosen so the sum is 1 (the floored set only grows while c is
    searched, so at most N passes)."""
    n = root.shape[0]
    w = root / root.sum()
    if w.min() >= floor:
        return w
    if floor * n >= 1.0:
        return np.full(n, 1.0 / n)
    floored = np.zeros(n, dtype=bool)
    for _ in range(n):
        free = ~floored
        c = root[free].sum() / (1.0 - floor * floored.sum())
        w = np.where(floored, floor, root / c)
        newly = free & (w < floor)
        if not newly.any():
            break
        floored |= newly
    w = np.where(floored, floor, w)
    return w / w.sum()  # exact trace 1 against rounding


def relationship(
    theta: np.ndarray, eps: float = DEFAULT_EPS, floor: float = DEFAULT_FLOOR
) -> Relationship:
    """Eq. 11 for a d x N `theta`, with `eps * I` added to Theta^T Theta and Omega's eigenvalues
    floored at `floor` (see the module docstring). Raises ValueError on a bad argument."""
    theta = np.asarray(theta, dtype=float)
    if theta.ndim != 2 or theta.shape[1] < 1:
        raise ValueError(f"theta must be a d x N matrix with N >= 1, got shape {theta.shape}")
    check_omega_params(eps, floor, theta.shape[1])
    if not np.all(np.isfinite(theta)):
        raise ValueError("theta has NaN or infinite entries; Omega is undefined")
    scale = float(np.abs(theta).max()) if theta.size else 0.0
    if not 1e-90 < scale < 1e90:  # the Gram product could under- or overflow
        return _relationship_scaled(theta, eps, floor)
    return relationship_unchecked(theta, eps, floor)


def check_omega_params(eps: float, floor: float, n: int) -> None:
    """ValueError naming the parameter unless eps >= 0 is finite and 0 < floor < 1/N."""
    if not (isinstance(eps, int | float) and np.isfinite(eps) and eps >= 0.0):
        raise ValueError(f"parameter 'omega_eps' must be a finite number >= 0, got {eps!r}")
    if not (isinstance(floor, int | float) and 0.0 < floor < 1.0 / n):
        raise ValueError(
            f"parameter 'omega_floor' must be a number in (0, 1/N) = (0, {1.0 / n:g}), "
            f"got {floor!r}"
        )


def relationship_unchecked(theta: np.ndarray, eps: float, floor: float) -> Relationship:
    """`relationship` for a finite float d x N array and valid eps, floor (the learners' hot
    path: one Gram product and one N x N eigendecomposition; the eps shift is added to the
    eigenvalues, which is the same as adding eps * I to the Gram matrix)."""
    vectors, weights = eq11_eigen(theta.T @ theta, theta, eps, floor)
    return Relationship(vectors, np.asarray(weights, dtype=float))


def eq11_eigen(
    gram: np.ndarray, theta: np.ndarray, eps: float, floor: float
) -> tuple[np.ndarray, list[float] | np.ndarray]:
    """Eq. 11 in eigen form from the Gram matrix `theta.T @ theta` already formed (a seed batch
    forms every seed's in one stacked product): (V, w) with Omega = V diag(w) V^T, V as LAPACK
    returns it (column-major). `theta` is needed only when the Gram matrix is too small or too
    large for this fast path."""
    s, v, info = dsyev(gram)
    top = s[-1]
    if info != 0 or not SAFE_LOW < top < SAFE_HIGH:
        rel = _relationship_scaled(theta, eps, floor)
        return rel.vectors, rel.weights
    return v, floored_weights_list([math.sqrt(max(x + eps, 0.0)) for x in s.tolist()], floor)


def _relationship_scaled(theta: np.ndarray, eps: float, floor: float) -> Relationship:
    """The same for Theta near zero or huge: scaled by its largest entry first."""
    n = theta.shape[1]
    scale = float(np.abs(theta).max()) if theta.size else 0.0
    if scale == 0.0:
        return identity_relationship(n)
    scaled = theta / scale  # not theta * (1 / scale): 1 / scale overflows for denormals
    eps_scaled = min(eps / scale / scale, _EPS_CAP)  # inf on overflow, capped
    gram = scaled.T @ scaled
    gram.flat[:: n + 1] += eps_scaled
    s, v = np.linalg.eigh(gram)
    # Relative to the largest eigenvalue, so that eps_scaled near _EPS_CAP cannot overflow.
    root = np.sqrt(np.maximum(s * (1.0 / s[-1]), 0.0))  # zeros (eps = 0) get floored
    return Relationship(v, floored_weights(root, floor))


def floored_weights_list(root: list[float], floor: float) -> list[float]:
    """`floored_weights` on a short list in plain Python (cheaper than numpy for N of a few)."""
    total = sum(root)
    w = [x / total for x in root]
    if min(w) >= floor:
        return w
    return floored_weights(np.asarray(root), floor).tolist()


def omega_from_theta(
    theta: np.ndarray, eps: float = DEFAULT_EPS, floor: float = DEFAULT_FLOOR
) -> np.ndarray:
    """Omega of Eq. 11 as an N x N matrix (symmetric, PD, trace 1, finite)."""
    return relationship(theta, eps, floor).omega


def regularizer_objective(
    theta: np.ndarray, rel: Relationship, lambda1: float, lambda2: float, eps: float = DEFAULT_EPS
) -> float:
    """`lambda1/2 tr(Theta Theta^T) + lambda2/2 [tr(Theta Omega^-1 Theta^T) + eps tr(Omega^-1)]`,
    the regularizer of Eq. 8 with the eps smoothing under which Eq. 11 is an exact minimizer."""
    rotated = theta @ rel.vectors  # columns along Omega's eigenvectors
    col_sq = np.einsum("dk,dk->k", rotated, rotated)
    inv_w = 1.0 / rel.weights
    return float(
        0.5 * lambda1 * col_sq.sum() + 0.5 * lambda2 * (col_sq @ inv_w + eps * inv_w.sum())
    )
