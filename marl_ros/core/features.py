"""State features phi(s) per domain, and the per-sub-action features of the paper,

    phi_i(s, a_i) = phi(s) (x) e_{a_i}

one state feature vector shared by all sub-actions, placed in the block of the chosen index. With
F = len(phi(s)) and A = the largest sub-action size, every theta_i has d = F * A entries and entry
`f * A + a` multiplies feature f when index a is chosen (the order of `np.kron(phi, e_a)`). The
learners keep Theta as an (F, A, N) array whose (F*A, N) reshape is the paper's d x N Theta;
padding indices (a >= size of sub-action i) are masked and never chosen.

Bases (`make_features(name, **params)`; every object has `n_features`, `__call__(state)`,
`many(states)` for a stack of states, `name`, `params`, and `spec()` to rebuild it):

- "gridworld": one-hot of the cell `row * cols + col` (6 x 9 map: F = 54, d = 162).
- "pst": independent discretization, one-hot of each state variable's value (per UAV location
  4, fuel 11, actuator 2, sensor 2, in the state's block order) plus a bias: F = 19 N + 1
  (N = 3: F = 58, d = 174).
- "helicopter": Gaussian radial basis functions per state dimension plus a bias (see `RBF`);
  centers evenly spaced on [-scale_j, scale_j] for each of the 12 state entries. Defaults:
  `centers=9`, scales 20 m (position), 10 m/s (velocity), 4 rad/s (rate), 0.13 (quaternion
  vector part), width = center spacing: F = 12 * 9 + 1 = 109, d = 436.
- "discrete": `IndependentDiscretization` for any discrete state: `cardinalities` (number of
  values of each state entry) and `bias`.
- "rbf": the same basis for any state dimension, for a simulator the learner has never seen:
  `make_features("rbf", state_dim=D)` (optional `scales` (list of D, default 1.0), `centers`,
  `width`). The learner node uses it when it learns D from the first observation.
- "pst_pairs": "pst" plus one-hots of pairs of state variables (`PSTPairs`: `pairs` "all",
  "locations", "uav", "location_fuel", "cross" or a list of them; N = 3, "all": F = 1465, 79
  active). "discrete_pairs": the same for any discrete state (`PairwiseDiscretization`).
- "helicopter_tiles": tile coding over the six per-axis pairs (xerr, u), (yerr, v), (zerr, w),
  (qx, p), (qy, q), (qz, r) (`HelicopterTiles`: `tilings`, `tiles`, `scales`, `pairs`;
  defaults F = 3073, 49 active). "helicopter_pair_rbf": 2-D Gaussian RBF grids over the same
  pairs (`HelicopterPairRBF`: `centers`, `width`, `scales`, `pairs`; defaults F = 295).

Every basis here has a compiled twin (`marl_ros.core.fast.basis`, bit for bit), so runs with any
of them can take the fast path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

FEATURE_NAMES = ("gridworld", "pst", "helicopter", "rbf", "discrete", "pst_pairs",
                 "helicopter_tiles", "helicopter_pair_rbf", "discrete_pairs")

# Helicopter state order: xerr yerr zerr u v w p q r qx qy qz (shared/specs/domains.md).
# The termination limits (20 m, 10 m/s; rates 4 rad/s of the 4 pi limit, attitudes sin(15 deg)):
# a policy must see the sign of a large drift to correct it, which RBFs concentrated near hover
# cannot show (tried: scales 2 m / 2 m/s drifted off in ~300 steps).
HELICOPTER_SCALES = (20.0, 20.0, 20.0, 10.0, 10.0, 10.0, 4.0, 4.0, 4.0, 0.13, 0.13, 0.13)


class Features:
    """Base class: `phi = features(state)` is a float64 vector of length `n_features`."""

    name: str = ""

    def __init__(self, **params: Any) -> None:
        self.params: dict[str, Any] = params
        self.n_features: int = 0
        self.state_dim: int = 0

    def __call__(self, state: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def many(self, states: np.ndarray) -> np.ndarray:
        """phi of each row of `states` (K, state_dim) as (K, n_features): row k equals
        `self(states[k])` exactly (bases override it with one array computation)."""
        if len(states) == 0:
            return np.zeros((0, self.n_features))
        return np.stack([self(s) for s in states])

    def spec(self) -> dict[str, Any]:
        """What `make_features(**spec)` needs to rebuild these features (JSON-serializable)."""
        return {"name": self.name, **self.params}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{type(self).__name__}({args}) [n_features={self.n_features}]"


class GridOneHot(Features):
    """One-hot of the grid cell: state [row, col] -> e_{row * cols + col}."""

    name = "gridworld"

    def __init__(self, rows: int = 6, cols: int = 9) -> None:
        _check_int("rows", rows, 1, 10_000)
        _check_int("cols", cols, 1, 10_000)
        super().__init__(rows=int(rows), cols=int(cols))
        self.rows, self.cols = int(rows), int(cols)
        self.n_features = self.rows * self.cols
        self.state_dim = 2

    def __call__(self, state: np.ndarray) -> np.ndarray:
        row, col = int(state[0]), int(state[1])
        if not (0 <= row < self.rows and 0 <= col < self.cols):
            raise ValueError(
                f"gridworld features: cell ({row}, {col}) is outside the "
                f"{self.rows} x {self.cols} grid"
            )
        phi = np.zeros(self.n_features)
        phi[row * self.cols + col] = 1.0
        return phi


class _DiscreteOneHots(Features):
    """A binary basis of a discrete state (entry j in 0..cardinalities[j]-1): the features
    `_active(values)` are 1, plus the last one if `bias`; `_active` takes (D,) or (K, D)."""

    cardinalities: np.ndarray
    _cards_unsigned: np.ndarray
    bias: bool

    def _active(self, values: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _values(self, state: np.ndarray) -> np.ndarray:
        """The state as integers (ValueError naming it unless each is in 0..card-1)."""
        values = np.asarray(state).astype(np.intp)
        if values.shape != (self.state_dim,) or _out_of_range(values, self._cards_unsigned):
            raise ValueError(
                f"{self.name} features: state {np.asarray(state)!r} outside the value ranges "
                f"0..card-1 with card = {self.cardinalities.tolist()}"
            )
        return values

    def __call__(self, state: np.ndarray) -> np.ndarray:
        phi = np.zeros(self.n_features)
        phi[self._active(self._values(state))] = 1.0
        if self.bias:
            phi[-1] = 1.0
        return phi

    def many(self, states: np.ndarray) -> np.ndarray:
        """`Features.many` as one array computation (equal to row by row, bit for bit)."""
        values = np.asarray(states).astype(np.intp)
        if values.ndim != 2 or values.shape[1] != self.state_dim or _out_of_range(
                values, self._cards_unsigned):
            return super().many(states)  # the row-by-row path names the bad state
        phi = np.zeros((len(values), self.n_features))
        phi[np.arange(len(values))[:, None], self._active(values)] = 1.0
        if self.bias:
            phi[:, -1] = 1.0
        return phi


class IndependentDiscretization(_DiscreteOneHots):
    """One-hot of each discrete state variable's value, concatenated, plus a bias feature
    (RLPy's IndependentDiscretization). `cardinalities[j]` is the number of values of state
    entry j (values 0..card-1)."""

    name = "discrete"

    def __init__(self, cardinalities: Sequence[int], bias: bool = True) -> None:
        cards = [int(c) for c in cardinalities]
        if not cards or min(cards) < 1:
            raise ValueError(f"cardinalities must be positive integers, got {cardinalities!r}")
        super().__init__(cardinalities=cards, bias=bool(bias))
        self.cardinalities = np.asarray(cards)
        self._cards_unsigned = self.cardinalities.astype(np.uintp)
        self.offsets = np.concatenate([[0], np.cumsum(cards)[:-1]]).astype(np.intp)
        self.bias = bool(bias)
        self.state_dim = len(cards)
        self.n_features = int(sum(cards)) + int(self.bias)

    def _active(self, values: np.ndarray) -> np.ndarray:
        return self.offsets + values


class PSTDiscretization(IndependentDiscretization):
    """PST: per UAV location (4), fuel (0..fuel_max), actuator (2), sensor (2), plus a bias."""

    name = "pst"

    def __init__(self, n_uavs: int = 3, fuel_max: int = 10) -> None:
        _check_int("n_uavs", n_uavs, 1, 1000)
        _check_int("fuel_max", fuel_max, 1, 10_000)
        n, f = int(n_uavs), int(fuel_max)
        super().__init__([4] * n + [f + 1] * n + [2] * n + [2] * n, bias=True)
        self.params = {"n_uavs": n, "fuel_max": f}


class RBF(Features):
    """Gaussian radial basis functions per state dimension, plus a bias:

        phi(s) = [exp(-((s_j - c_jk) / sigma_j)^2 / 2) for j, k] + [1]

    with `centers` centers c_jk evenly spaced on [-scales[j], scales[j]] and sigma_j = `width`
    times the spacing (for one center: c = 0, sigma = scales[j]). F = state_dim * centers + 1.
    States far outside the range still get the nearest edge RBF's (small) activation and the
    bias, so the basis is defined everywhere."""

    name = "rbf"

    def __init__(
        self,
        state_dim: int,
        scales: Sequence[float] | float = 1.0,
        centers: int = 5,
        width: float = 1.0,
    ) -> None:
        _check_int("state_dim", state_dim, 1, 10_000)
        _check_int("centers", centers, 1, 1000)
        if isinstance(scales, int | float):
            scales = [float(scales)] * int(state_dim)
        scales = _positive_numbers("scales", scales, int(state_dim), "one per state dimension")
        _check_positive("width", width)
        super().__init__(
            state_dim=int(state_dim), scales=scales, centers=int(centers), width=float(width)
        )
        self.state_dim = int(state_dim)
        scale = np.asarray(scales)
        unit = np.linspace(-1.0, 1.0, int(centers)) if centers > 1 else np.zeros(1)
        self._centers = (scale[:, None] * unit[None, :]).ravel()  # (D * K,)
        spacing = 2.0 * scale / (centers - 1) if centers > 1 else scale
        self._inv_sigma = np.repeat(1.0 / (width * spacing), int(centers))
        self._repeat = int(centers)
        self.n_features = self.state_dim * int(centers) + 1
        self._phi = np.ones(self.n_features)

    def __call__(self, state: np.ndarray) -> np.ndarray:
        z = (np.repeat(state, self._repeat) - self._centers) * self._inv_sigma
        phi = np.empty(self.n_features)
        np.exp(-0.5 * z * z, out=phi[:-1])
        phi[-1] = 1.0
        return phi

    def many(self, states: np.ndarray) -> np.ndarray:
        """`Features.many` as one array computation (equal to row by row, bit for bit)."""
        states = np.asarray(states, dtype=float)
        z = (np.repeat(states, self._repeat, axis=1) - self._centers) * self._inv_sigma
        phi = np.empty((len(states), self.n_features))
        np.exp(-0.5 * z * z, out=phi[:, :-1])
        phi[:, -1] = 1.0
        return phi


class HelicopterRBF(RBF):
    """`RBF` on the helicopter's 12 observable state entries with `HELICOPTER_SCALES`."""

    name = "helicopter"

    def __init__(
        self, scales: Sequence[float] | None = None, centers: int = 9, width: float = 1.0
    ) -> None:
        scales = list(HELICOPTER_SCALES if scales is None else scales)
        super().__init__(12, scales=scales, centers=centers, width=width)
        self.params = {"scales": scales, "centers": int(centers), "width": float(width)}


# ----- pairwise conjunctions of discrete state variables (PST) -----------------------------------


class PairwiseDiscretization(_DiscreteOneHots):
    """`IndependentDiscretization` plus a one-hot over the joint values of chosen pairs of state
    variables, plus a bias:

        phi(s) = [e_{s_j} for each variable j] + [e_{(s_i, s_j)} for each pair (i, j)] + [1]

    Pair (i, j) has card_i * card_j cells, cell `s_i * card_j + s_j`. F = sum_j card_j +
    sum_pairs card_i card_j + bias; exactly D + P + bias features are 1 in every state (D
    variables, P pairs), all others 0. `pairs` is "all" (every i < j, in lexicographic order) or
    a list of [i, j] with i < j, kept in the given order."""

    name = "discrete_pairs"

    def __init__(self, cardinalities: Sequence[int], pairs: str | Sequence[Sequence[int]] = "all",
                 bias: bool = True) -> None:
        cards = [int(c) for c in cardinalities]
        if not cards or min(cards) < 1:
            raise ValueError(f"cardinalities must be positive integers, got {cardinalities!r}")
        pair_list = _pair_list(pairs, len(cards), ordered=True)
        super().__init__(cardinalities=cards, pairs=_json_pairs(pairs), bias=bool(bias))
        # active feature k of a state is s[first_k] * mult_k + s[second_k] + base_k (mult_k = 0
        # for the independent one-hots): one array expression per state
        card = np.asarray(cards, dtype=np.intp)
        first = np.array([i for i, _ in pair_list], dtype=np.intp)
        second = np.array([j for _, j in pair_list], dtype=np.intp)
        sizes = card[first] * card[second]
        singles = np.arange(len(cards), dtype=np.intp)
        self._first = np.concatenate([singles, first])
        self._second = np.concatenate([singles, second])
        self._mult = np.concatenate([np.zeros(len(cards), np.intp), card[second]])
        blocks = np.concatenate([card, sizes])
        self._base = np.concatenate([[0], np.cumsum(blocks)[:-1]]).astype(np.intp)
        self.cardinalities = card
        self._cards_unsigned = card.astype(np.uintp)
        self.pair_list = pair_list
        self.bias = bool(bias)
        self.state_dim = len(cards)
        self.n_active = len(cards) + len(pair_list) + int(self.bias)
        self.n_features = int(blocks.sum()) + int(self.bias)

    def _active(self, values: np.ndarray) -> np.ndarray:
        return values[..., self._first] * self._mult + values[..., self._second] + self._base


#: the named groups of state-variable pairs `PSTPairs` takes (`pst_pair_group`)
PST_PAIR_GROUPS = ("all", "locations", "uav", "location_fuel", "cross")


def pst_pair_group(group: str, n_uavs: int) -> list[tuple[int, int]]:
    """The state-variable pairs (i < j) of a `PST_PAIR_GROUPS` group for N = `n_uavs`; the PST
    state's variable `kind * N + uav` is kind 0 location, 1 fuel, 2 actuator, 3 sensor."""
    n = int(n_uavs)
    everything = [(i, j) for i in range(4 * n) for j in range(i + 1, 4 * n)]
    if group == "all":
        return everything
    if group == "locations":
        return [(i, j) for i, j in everything if j < n]
    if group == "uav":
        return [(i, j) for i, j in everything if i % n == j % n]
    if group == "location_fuel":
        return [(u, n + u) for u in range(n)]
    if group == "cross":
        return [(i, j) for i, j in everything if i % n != j % n]
    raise ValueError(f"parameter 'pairs' must be one of {', '.join(PST_PAIR_GROUPS)} or a list "
                     f"of them, got {group!r}")


class PSTPairs(PairwiseDiscretization):
    """PST: the independent discretization of `PSTDiscretization` (location 4, fuel 0..fuel_max,
    actuator 2, sensor 2 per UAV) plus one-hots of pairs of state variables, plus a bias.
    Conjunctions are what PST's rewards are made of: the surveillance reward needs one UAV at
    COMMS AND another at SURVEIL with a running sensor, and a UAV's value of moving depends on
    its fuel AND its location; a sum of independent one-hots cannot express either.

    `pairs`: a group of `PST_PAIR_GROUPS` or a list of them (their union, in lexicographic
    order): "all" every pair of the 4N variables; "locations" (loc_i, loc_j); "uav" the six
    pairs within each UAV's (loc, fuel, actuator, sensor); "location_fuel" (loc_i, fuel_i);
    "cross" every pair of variables of two different UAVs. Binary; F and the number active in
    every state for N = 3, fuel_max = 10 (the independent part: 57 + bias):

        pairs                 F     active
        all                1465       79
        locations           106       16
        uav                 382       31
        location_fuel       190       16
        cross              1141       61
        [locations, uav]    430       34
    """

    name = "pst_pairs"

    def __init__(self, n_uavs: int = 3, fuel_max: int = 10,
                 pairs: str | Sequence[str] = "all") -> None:
        _check_int("n_uavs", n_uavs, 1, 1000)
        _check_int("fuel_max", fuel_max, 1, 10_000)
        n, f = int(n_uavs), int(fuel_max)
        groups = [pairs] if isinstance(pairs, str) else pairs
        if not isinstance(groups, Sequence) or not groups or not all(
                isinstance(g, str) for g in groups):
            raise ValueError(f"parameter 'pairs' must be one of {', '.join(PST_PAIR_GROUPS)} or "
                             f"a non-empty list of them, got {pairs!r}")
        chosen = sorted({pair for group in groups for pair in pst_pair_group(group, n)})
        super().__init__([4] * n + [f + 1] * n + [2] * n + [2] * n, chosen, bias=True)
        self.params = {"n_uavs": n, "fuel_max": f,
                       "pairs": pairs if isinstance(pairs, str) else list(pairs)}


def _pair_list(pairs: Any, n_vars: int, ordered: bool) -> list[tuple[int, int]]:
    """`pairs` of state indices as (i, j) tuples, distinct, i != j (with `ordered`: i < j, and
    "all" is every such pair); ValueError naming the parameter."""
    if ordered and pairs == "all":
        return [(i, j) for i in range(n_vars) for j in range(i + 1, n_vars)]
    if ordered:
        shape = f"'all' or a non-empty list of distinct [i, j] with 0 <= i < j < {n_vars}"
    else:
        shape = f"a non-empty list of distinct [i, j] of state indices 0..{n_vars - 1} with i != j"
    problem = f"parameter 'pairs' must be {shape}, got {pairs!r}"
    if isinstance(pairs, str) or not isinstance(pairs, Sequence) or not pairs:
        raise ValueError(problem)
    out: list[tuple[int, int]] = []
    for pair in pairs:
        if isinstance(pair, str) or not isinstance(pair, Sequence) or len(pair) != 2 or not all(
                isinstance(v, int | np.integer) and not isinstance(v, bool) for v in pair):
            raise ValueError(problem)
        i, j = int(pair[0]), int(pair[1])
        if not (0 <= i < n_vars and 0 <= j < n_vars and (i < j if ordered else i != j)) or (
                (i, j) in out):
            raise ValueError(problem)
        out.append((i, j))
    return out


def _json_pairs(pairs: Any) -> Any:
    """`pairs` as JSON keeps it ("all" or a list of [i, j] lists), for `spec()`."""
    return pairs if isinstance(pairs, str) else [[int(i), int(j)] for i, j in pairs]


def _out_of_range(values: np.ndarray, cards_unsigned: np.ndarray) -> bool:
    """Whether any integer value is outside 0..card-1 (as unsigned, negative values wrap to huge
    ones: one comparison checks both bounds)."""
    return bool((values.view(np.uintp) >= cards_unsigned).any())


# ----- per-axis pairs of continuous state entries (helicopter) -----------------------------------

#: (position error, velocity) and (orientation, angular rate) of each body axis, as indices of
#: the helicopter state `xerr yerr zerr u v w p q r qx qy qz`: (xerr, u), (yerr, v), (zerr, w),
#: (qx, p), (qy, q), (qz, r). Each pair is what one axis' hover controller feeds back on.
HELICOPTER_AXIS_PAIRS = ((0, 3), (1, 4), (2, 5), (9, 6), (10, 7), (11, 8))


class _HelicopterPairs(Features):
    """The parameters shared by the pair bases: `scales` (12: entry j spans [-scales[j],
    scales[j]]) and `pairs` (of state indices; default `HELICOPTER_AXIS_PAIRS`)."""

    def _pairs_and_scales(self, pairs: Any, scales: Any) -> tuple[np.ndarray, np.ndarray]:
        """(2, P) state indices of the pairs' first and second entries, and their (2, P)
        scales (ValueError naming the parameter)."""
        pair_list = _pair_list(pairs, 12, ordered=False)
        scales = _positive_numbers("scales", scales, 12, "one per helicopter state entry")
        columns = np.array(pair_list, dtype=np.intp).T
        return columns, np.asarray(scales)[columns]


class HelicopterTiles(_HelicopterPairs):
    """Tile coding over pairs of helicopter state entries, plus a bias. For every pair (a, b)
    and tiling t, a grid of `tiles` x `tiles` tiles of width w_j = 2 scales[j] / tiles over
    [-scales[j], scales[j]], shifted by -o_tk w_j with the deterministic offsets (Sutton & Barto
    2018, Sec. 9.5.4: displacement (1, 3), fractions of a tile)

        o_t0 = (t mod T) / T,    o_t1 = (3 t mod T) / T;

    (T not a multiple of 3 gives T distinct offsets in each dimension; powers of 2 are usual).
    Coordinate x_j falls in tile clip(floor(x_j / w_j + tiles / 2 + o_tk), 0, tiles - 1), that
    is floor((x_j + scales[j]) / w_j + o_tk) clipped: an out-of-range value goes to the edge
    tile. Feature (pair p, tiling t, tiles (m0, m1)) is number ((p * T + t) * tiles + m0) *
    tiles + m1. Binary: F = P * T * tiles^2 + 1, P * T + 1 active. Defaults (six axis pairs, T
    = 8, 8 tiles, `HELICOPTER_SCALES`): F = 3073, 49 active, the tilings together resolving 2
    scales / (tiles * T) (0.625 m, 0.31 m/s, 0.125 rad/s, 0.004 of the quaternion)."""

    name = "helicopter_tiles"

    def __init__(self, tilings: int = 8, tiles: int = 8, scales: Sequence[float] | None = None,
                 pairs: Sequence[Sequence[int]] | None = None) -> None:
        _check_int("tilings", tilings, 1, 1024)
        _check_int("tiles", tiles, 1, 1024)
        scales = list(HELICOPTER_SCALES if scales is None else scales)
        pairs = [list(p) for p in (HELICOPTER_AXIS_PAIRS if pairs is None else pairs)]
        columns, scale = self._pairs_and_scales(pairs, scales)
        super().__init__(tilings=int(tilings), tiles=int(tiles),
                         scales=[float(x) for x in scales], pairs=_json_pairs(pairs))
        n_pairs, t, n = columns.shape[1], int(tilings), int(tiles)
        self.state_dim = 12
        self._columns = columns
        self._inv_width = n / (2.0 * scale[:, :, None])  # (2, P, 1)
        steps = np.arange(t)
        offsets = np.stack([steps % t, (3 * steps) % t]).astype(float) / t
        self._shift = (n / 2.0 + offsets)[:, None, :]  # (2, 1, T)
        self._base = (np.arange(n_pairs * t) * n * n).reshape(n_pairs, t)
        self._per_state = n_pairs * t
        self._last = float(n - 1)
        self.tiles = n
        self.n_active = n_pairs * t + 1
        self.n_features = n_pairs * t * n * n + 1

    def _active(self, x: np.ndarray) -> np.ndarray:
        """The active tiles' feature numbers for pair values `x` (..., 2, P): (..., P, T)."""
        u = x[..., None] * self._inv_width + self._shift
        # clipped to [0, tiles - 1] first, truncation is the floor
        np.maximum(u, 0.0, out=u)
        tile = np.minimum(u, self._last, out=u).astype(np.intp)
        active = tile[..., 0, :, :] * self.tiles
        active += tile[..., 1, :, :]
        active += self._base
        return active

    def __call__(self, state: np.ndarray) -> np.ndarray:
        phi = np.zeros(self.n_features)
        phi[self._active(np.asarray(state, dtype=float)[self._columns])] = 1.0
        phi[-1] = 1.0
        return phi

    def many(self, states: np.ndarray) -> np.ndarray:
        """`Features.many` as one array computation (equal to row by row, bit for bit)."""
        states = np.asarray(states, dtype=float)
        active = self._active(states[:, self._columns]).reshape(len(states), self._per_state)
        phi = np.zeros((len(states), self.n_features))
        phi[np.arange(len(states))[:, None], active] = 1.0
        phi[:, -1] = 1.0
        return phi


class HelicopterPairRBF(_HelicopterPairs):
    """Gaussian RBFs on a `centers` x `centers` grid over each pair (a, b) of helicopter state
    entries, plus a bias:

        phi_{p,k,l}(s) = exp(-(((s_a - c_ak) / sigma_a)^2 + ((s_b - c_bl) / sigma_b)^2) / 2)

    centers evenly spaced on [-scales[j], scales[j]], sigma_j = `width` times their spacing
    (one center: c = 0, sigma = scales[j]), as `RBF` per entry. Feature (p, k, l) is number
    (p * centers + k) * centers + l. F = P * centers^2 + 1; defaults (six axis pairs, 7
    centers, `HELICOPTER_SCALES`): F = 295."""

    name = "helicopter_pair_rbf"

    def __init__(self, centers: int = 7, width: float = 1.0,
                 scales: Sequence[float] | None = None,
                 pairs: Sequence[Sequence[int]] | None = None) -> None:
        _check_int("centers", centers, 1, 1000)
        _check_positive("width", width)
        scales = list(HELICOPTER_SCALES if scales is None else scales)
        pairs = [list(p) for p in (HELICOPTER_AXIS_PAIRS if pairs is None else pairs)]
        columns, scale = self._pairs_and_scales(pairs, scales)
        super().__init__(centers=int(centers), width=float(width),
                         scales=[float(x) for x in scales], pairs=_json_pairs(pairs))
        k = int(centers)
        unit = np.linspace(-1.0, 1.0, k) if k > 1 else np.zeros(1)
        spacing = 2.0 * scale / (k - 1) if k > 1 else scale
        self.state_dim = 12
        self._columns = columns
        self._centers = scale[:, :, None] * unit  # (2, P, K)
        self._inv_sigma = (1.0 / (width * spacing))[:, :, None]
        self.n_features = columns.shape[1] * k * k + 1

    def _bumps(self, x: np.ndarray) -> np.ndarray:
        """exp(-(z_a^2 + z_b^2) / 2) for pair values `x` (..., 2, P): (..., P, K, K)."""
        z = (x[..., None] - self._centers) * self._inv_sigma
        z = z * z
        return np.exp(-0.5 * (z[..., 0, :, :, None] + z[..., 1, :, None, :]))

    def __call__(self, state: np.ndarray) -> np.ndarray:
        phi = np.empty(self.n_features)
        phi[:-1] = self._bumps(np.asarray(state, dtype=float)[self._columns]).ravel()
        phi[-1] = 1.0
        return phi

    def many(self, states: np.ndarray) -> np.ndarray:
        """`Features.many` as one array computation (equal to row by row, bit for bit)."""
        states = np.asarray(states, dtype=float)
        phi = np.empty((len(states), self.n_features))
        phi[:, :-1] = self._bumps(states[:, self._columns]).reshape(len(states),
                                                                    self.n_features - 1)
        phi[:, -1] = 1.0
        return phi


_FACTORIES = {
    "gridworld": GridOneHot,
    "pst": PSTDiscretization,
    "helicopter": HelicopterRBF,
    "rbf": RBF,
    "discrete": IndependentDiscretization,
    "discrete_pairs": PairwiseDiscretization,
    "pst_pairs": PSTPairs,
    "helicopter_tiles": HelicopterTiles,
    "helicopter_pair_rbf": HelicopterPairRBF,
}


def make_features(name: str, **params: Any) -> Features:
    """Features by name (`FEATURE_NAMES`); unknown names or parameters raise ValueError listing
    the valid ones."""
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise ValueError(
            f"unknown features {name!r}; valid: {', '.join(FEATURE_NAMES)}"
        ) from None
    try:
        return factory(**params)
    except TypeError as err:  # unknown keyword
        raise ValueError(f"bad parameters for features {name!r}: {err}") from None


def domain_features(
    name: str,
    params: Mapping[str, Any],
    *,
    state_dim: int,
    n_sub_actions: int,
    grid_shape: tuple[int, int] | None = None,
) -> Features:
    """Features `name` for a domain, the domain's facts filling in what `params` leaves out: the
    grid size for "gridworld", the number of UAVs for "pst" and "pst_pairs", the state length
    for "rbf". The
    in-process runner (facts from the domain object) and the learner node (facts from the sim's
    observations and sim_info) both build their features here, so they always agree."""
    params = dict(params)
    if name == "gridworld" and grid_shape is not None:
        params.setdefault("rows", int(grid_shape[0]))
        params.setdefault("cols", int(grid_shape[1]))
    if name in ("pst", "pst_pairs"):
        params.setdefault("n_uavs", int(n_sub_actions))
    if name == "rbf":
        params.setdefault("state_dim", int(state_dim))
    return make_features(name, **params)


def sub_action_features(phi: np.ndarray, index: int, n_indices: int) -> np.ndarray:
    """The paper's phi_i(s, a_i) = phi(s) (x) e_{a_i} as an explicit vector of length
    F * n_indices (the learners never build it; tests and the reference benchmark do)."""
    e = np.zeros(n_indices)
    e[index] = 1.0
    return np.kron(phi, e)


def _check_int(name: str, value: Any, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not (
        low <= value <= high
    ):
        raise ValueError(f"parameter '{name}' must be an integer in [{low}, {high}], got {value!r}")


def _check_positive(name: str, value: Any) -> None:
    """ValueError naming the parameter unless `value` is a positive finite number."""
    if not (isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value)
            and value > 0):
        raise ValueError(f"parameter '{name}' must be a positive number, got {value!r}")


def _positive_numbers(name: str, values: Any, count: int, what: str) -> list[float]:
    """`values` as `count` positive finite floats (ValueError naming the parameter)."""
    problem = f"parameter '{name}' must be {count} positive numbers ({what}), got {values!r}"
    try:
        out = [float(x) for x in values] if not isinstance(values, str) else []
    except (TypeError, ValueError):
        raise ValueError(problem) from None
    if len(out) != count or not all(np.isfinite(x) and x > 0 for x in out):
        raise ValueError(problem)
    return out
