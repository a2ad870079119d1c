"""State features phi(s), compiled: `GridOneHot`, `IndependentDiscretization` (so
`PSTDiscretization`), `PairwiseDiscretization` (so `PSTPairs`) and `RBF` (so `HelicopterRBF`) of
`marl_ros.core.features`, the same operations in the same order (numpy's own `exp` loop for the
RBFs), so the same bits.

`pack_features(features)` turns a features object into its parameter tuple; `phi_into(basis,
state, phi)` dispatches on the tuple's type when compiling.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numba import njit
from numba.extending import overload

from marl_ros.core import features as feats
from marl_ros.core.fast import cache  # noqa: F401  (before the first cached function)
from marl_ros.core.fast.native import exp_into


class GridBasis(NamedTuple):
    """`GridOneHot`: one-hot of `row * cols + col`."""

    rows: int
    cols: int


class DiscreteBasis(NamedTuple):
    """The binary bases of a discrete state (`IndependentDiscretization`,
    `PairwiseDiscretization`): feature s[first_k] * mult_k + s[second_k] + base_k is 1 for
    every k (mult_k = 0 for the one-hot of a single entry), plus a bias."""

    first: np.ndarray  # int64 (K,)
    second: np.ndarray  # int64 (K,)
    mult: np.ndarray  # int64 (K,)
    base: np.ndarray  # int64 (K,)
    cards: np.ndarray  # int64 (D,)
    bias: bool


class RBFBasis(NamedTuple):
    """`RBF`: Gaussian bumps per state entry, plus a bias."""

    centers: np.ndarray  # (D * K,)
    inv_sigma: np.ndarray  # (D * K,)
    repeat: int  # K
    z: np.ndarray  # work (D * K,)
    call: np.ndarray  # int64 work (5,) for the exp loop


def pack_features(features: feats.Features) -> GridBasis | DiscreteBasis | RBFBasis:
    """The compiled basis equal to `features` (TypeError for a basis it does not have)."""
    if isinstance(features, feats.GridOneHot):
        return GridBasis(features.rows, features.cols)
    if isinstance(features, feats.IndependentDiscretization):
        singles = np.arange(features.state_dim, dtype=np.int64)
        return DiscreteBasis(singles, singles, np.zeros_like(singles),
                             features.offsets.astype(np.int64),
                             features.cardinalities.astype(np.int64), features.bias)
    if isinstance(features, feats.PairwiseDiscretization):
        return DiscreteBasis(*(x.astype(np.int64) for x in (
            features._first, features._second, features._mult, features._base,
            features.cardinalities)), features.bias)
    if isinstance(features, feats.RBF):
        return RBFBasis(features._centers.copy(), features._inv_sigma.copy(), features._repeat,
                        np.empty(features._centers.shape[0]), np.zeros(5, np.int64))
    raise TypeError(f"no compiled features for {features!r}")


def compiled_features(features: Any) -> bool:
    """Whether `pack_features` has a compiled twin of this features object."""
    return isinstance(features, feats.GridOneHot | feats.IndependentDiscretization
                      | feats.PairwiseDiscretization | feats.RBF)


@njit(cache=True)
def grid_phi(basis, state, phi):
    """`GridOneHot.__call__`."""
    row, col = int(state[0]), int(state[1])
    if not (0 <= row < basis.rows and 0 <= col < basis.cols):
        raise ValueError("gridworld features: the cell is outside the grid")
    phi[:] = 0.0
    phi[row * basis.cols + col] = 1.0


@njit(cache=True)
def discrete_phi(basis, state, phi):
    """`_DiscreteOneHots.__call__` (`IndependentDiscretization`, `PairwiseDiscretization`)."""
    phi[:] = 0.0
    for j in range(basis.cards.shape[0]):
        if not 0 <= int(state[j]) < basis.cards[j]:
            raise ValueError("discrete features: a state entry is outside its value range")
    for k in range(basis.first.shape[0]):
        phi[int(state[basis.first[k]]) * basis.mult[k] + int(state[basis.second[k]])
            + basis.base[k]] = 1.0
    if basis.bias:
        phi[phi.shape[0] - 1] = 1.0


@njit(cache=True)
def rbf_phi(basis, state, phi):
    """`RBF.__call__`: z = (repeat(s) - c) * inv_sigma, phi = exp(-0.5 * z * z), bias."""
    z, k = basis.z, basis.repeat
    for j in range(z.shape[0]):
        zj = (state[j // k] - basis.centers[j]) * basis.inv_sigma[j]
        z[j] = -0.5 * zj * zj
    exp_into(z, phi[:-1], basis.call)
    phi[phi.shape[0] - 1] = 1.0


_KERNELS = {GridBasis: grid_phi, DiscreteBasis: discrete_phi, RBFBasis: rbf_phi}


def phi_into(basis, state, phi):
    """phi(state) into `phi` (compiled code only)."""
    raise NotImplementedError("compiled code only")


@overload(phi_into)
def _phi_into(basis, state, phi):
    kernel = _KERNELS.get(getattr(basis, "instance_class", None))
    if kernel is None:
        raise TypeError(f"no compiled features for {basis}")
    return lambda basis, state, phi: kernel(basis, state, phi)
