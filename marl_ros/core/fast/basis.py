"""State features phi(s), compiled: `GridOneHot`, `IndependentDiscretization` (so
`PSTDiscretization`), `PairwiseDiscretization` (so `PSTPairs`), `RBF` (so `HelicopterRBF`),
`HelicopterTiles` and `HelicopterPairRBF` of `marl_ros.core.features`, the same operations in the
same order (numpy's own `exp` loop for the RBFs), so the same bits.

`pack_features(features)` turns a features object into its parameter tuple, in the one type of
every basis (`AnyBasis`); `phi_into(basis, state, phi)` dispatches on its `kind`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from marl_ros.core import features as feats
from marl_ros.core.fast import cache  # noqa: F401  (before the first cached function)
from marl_ros.core.fast.native import c_arrays, exp_into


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


class TilesBasis(NamedTuple):
    """`HelicopterTiles`: per pair p and tiling t, the tile of each of the pair's two entries
    c, clip(s[columns[c, p]] * inv_width[c, p] + shift[c, t], 0, last) truncated; feature
    tile_0 * tiles + tile_1 + base[p, t] is 1, plus the bias."""

    columns: np.ndarray  # int64 (2, P)
    inv_width: np.ndarray  # (2, P)
    shift: np.ndarray  # (2, T)
    base: np.ndarray  # int64 (P, T)
    last: float  # tiles - 1
    tiles: int


class PairRBFBasis(NamedTuple):
    """`HelicopterPairRBF`: exp(-0.5 * (z_a^2 + z_b^2)) on a K x K grid per pair, plus a bias."""

    columns: np.ndarray  # int64 (2, P)
    centers: np.ndarray  # (2, P, K)
    inv_sigma: np.ndarray  # (2, P)
    z: np.ndarray  # work (2, P, K): the squared scaled distances
    arg: np.ndarray  # work (P * K * K,): exp's argument
    call: np.ndarray  # int64 work (5,) for the exp loop


Basis = GridBasis | DiscreteBasis | RBFBasis | TilesBasis | PairRBFBasis


class AnyBasis(NamedTuple):
    """Any basis in one type, `kind` the index of its slot (the others idle): a kernel that
    takes it compiles once for every basis, not once per basis (see `sims.AnySim`)."""

    kind: int  # GRID, DISCRETE, RBF, TILES or PAIR_RBF
    grid: GridBasis
    discrete: DiscreteBasis
    rbf: RBFBasis
    tiles: TilesBasis
    pair_rbf: PairRBFBasis


GRID, DISCRETE, RBF, TILES, PAIR_RBF = range(5)
_KINDS = (GridBasis, DiscreteBasis, RBFBasis, TilesBasis, PairRBFBasis)


def _idle() -> list[Basis]:
    """A basis of each kind of the right types, for the idle slots (never run)."""
    z, zi = np.zeros, (lambda *shape: np.zeros(shape, np.int64))
    return [GridBasis(0, 0), DiscreteBasis(zi(0), zi(0), zi(0), zi(0), zi(0), False),
            RBFBasis(z(0), z(0), 0, z(0), zi(5)),
            TilesBasis(zi(2, 0), z((2, 0)), z((2, 0)), zi(0, 0), 0.0, 0),
            PairRBFBasis(zi(2, 0), z((2, 0, 0)), z((2, 0)), z((2, 0, 0)), z(0), zi(5))]


def pack_features(features: feats.Features) -> AnyBasis:
    """The compiled basis equal to `features`, as the one type of every basis (TypeError for a
    basis it does not have)."""
    own = c_arrays(_pack_own(features))
    slots = _idle()
    kind = _KINDS.index(type(own))
    slots[kind] = own
    return AnyBasis(kind, *slots)


def _pack_own(features: feats.Features) -> Basis:
    """The basis's own tuple (views of the features' arrays: `pack_features` copies them)."""
    if isinstance(features, feats.GridOneHot):
        return GridBasis(int(features.rows), int(features.cols))
    if isinstance(features, feats.IndependentDiscretization):
        singles = np.arange(features.state_dim, dtype=np.int64)
        return DiscreteBasis(singles, singles, np.zeros_like(singles),
                             features.offsets.astype(np.int64),
                             features.cardinalities.astype(np.int64), bool(features.bias))
    if isinstance(features, feats.PairwiseDiscretization):
        return DiscreteBasis(*(x.astype(np.int64) for x in (
            features._first, features._second, features._mult, features._base,
            features.cardinalities)), bool(features.bias))
    if isinstance(features, feats.RBF):
        return RBFBasis(features._centers.astype(float), features._inv_sigma.astype(float),
                        int(features._repeat),
                        np.empty(features._centers.shape[0]), np.zeros(5, np.int64))
    if isinstance(features, feats.HelicopterTiles):
        return TilesBasis(features._columns.astype(np.int64), features._inv_width[:, :, 0],
                          features._shift[:, 0, :], features._base.astype(np.int64),
                          float(features._last), int(features.tiles))
    if isinstance(features, feats.HelicopterPairRBF):
        centers = features._centers
        return PairRBFBasis(features._columns.astype(np.int64), centers,
                            features._inv_sigma[:, :, 0], np.empty(centers.shape),
                            np.empty(features.n_features - 1), np.zeros(5, np.int64))
    raise TypeError(f"no compiled features for {features!r}")


def compiled_features(features: Any) -> bool:
    """Whether `pack_features` has a compiled twin of this features object."""
    return isinstance(features, feats.GridOneHot | feats.IndependentDiscretization
                      | feats.PairwiseDiscretization | feats.RBF | feats.HelicopterTiles
                      | feats.HelicopterPairRBF)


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


@njit(cache=True, inline="always")
def _tile(columns, inv_width, shift, last, state, c, p, t):
    """The tile of pair p's entry c in tiling t: `HelicopterTiles._active`'s x * inv_width +
    shift, np.maximum(., 0), np.minimum(., last), truncated."""
    u = state[columns[c, p]] * inv_width[c, p] + shift[c, t]
    if math.isnan(u):  # numpy's cast of NaN gives no tile either (an IndexError there)
        raise ValueError("helicopter tile features: a state entry is NaN")
    if u < 0.0:
        u = 0.0
    if u > last:
        u = last
    return int(u)


@njit(cache=True)
def tiles_phi(basis, state, phi):
    """`HelicopterTiles.__call__`: one tile per pair and tiling, plus the bias."""
    # the arrays taken out of the tuple once: each `basis.<array>` in the loop took and
    # dropped a reference (an atomic increment and decrement that numba did not prune), which
    # made the 24 tiles 2.2 us instead of 0.1
    columns, inv_width, shift, base = basis.columns, basis.inv_width, basis.shift, basis.base
    last, tiles = basis.last, basis.tiles
    phi[:] = 0.0
    n_pairs, n_tilings = base.shape
    for p in range(n_pairs):
        for t in range(n_tilings):
            phi[_tile(columns, inv_width, shift, last, state, 0, p, t) * tiles
                + _tile(columns, inv_width, shift, last, state, 1, p, t) + base[p, t]] = 1.0
    phi[phi.shape[0] - 1] = 1.0


@njit(cache=True)
def pair_rbf_phi(basis, state, phi):
    """`HelicopterPairRBF.__call__`: z = ((s - c) * inv_sigma)^2 per entry, exp(-0.5 * (z_a +
    z_b)) over each pair's grid (numpy's exp loop), plus the bias."""
    z, arg = basis.z, basis.arg
    _, n_pairs, k = z.shape
    for c in range(2):
        for p in range(n_pairs):
            for m in range(k):
                zj = (state[basis.columns[c, p]] - basis.centers[c, p, m]) * basis.inv_sigma[c, p]
                z[c, p, m] = zj * zj
    for p in range(n_pairs):
        for m in range(k):
            for n in range(k):
                arg[(p * k + m) * k + n] = -0.5 * (z[0, p, m] + z[1, p, n])
    exp_into(arg, phi[:-1], basis.call)
    phi[phi.shape[0] - 1] = 1.0


@njit(cache=True)
def phi_into(basis, state, phi):
    """phi(state) into `phi` for an `AnyBasis`."""
    if basis.kind == GRID:
        grid_phi(basis.grid, state, phi)
    elif basis.kind == DISCRETE:
        discrete_phi(basis.discrete, state, phi)
    elif basis.kind == RBF:
        rbf_phi(basis.rbf, state, phi)
    elif basis.kind == TILES:
        tiles_phi(basis.tiles, state, phi)
    else:
        pair_rbf_phi(basis.pair_rbf, state, phi)
