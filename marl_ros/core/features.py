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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

FEATURE_NAMES = ("gridworld", "pst", "helicopter", "rbf", "discrete")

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


class IndependentDiscretization(Features):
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

    def __call__(self, state: np.ndarray) -> np.ndarray:
        values = np.asarray(state).astype(np.intp)
        # as unsigned, negative values wrap to huge ones: one comparison checks both bounds
        if values.shape != (self.state_dim,) or (
            values.view(np.uintp) >= self._cards_unsigned
        ).any():
            raise ValueError(
                f"{self.name} features: state {np.asarray(state)!r} outside the value ranges "
                f"0..card-1 with card = {self.cardinalities.tolist()}"
            )
        phi = np.zeros(self.n_features)
        phi[self.offsets + values] = 1.0
        if self.bias:
            phi[-1] = 1.0
        return phi

    def many(self, states: np.ndarray) -> np.ndarray:
        """`Features.many` as one array computation (equal to row by row, bit for bit)."""
        values = np.asarray(states).astype(np.intp)
        if values.ndim != 2 or values.shape[1] != self.state_dim or (
            values.view(np.uintp) >= self._cards_unsigned
        ).any():
            return super().many(states)  # the row-by-row path names the bad state
        phi = np.zeros((len(values), self.n_features))
        phi[np.arange(len(values))[:, None], self.offsets + values] = 1.0
        if self.bias:
            phi[:, -1] = 1.0
        return phi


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
        scales = [float(x) for x in scales]
        if len(scales) != state_dim or not all(np.isfinite(x) and x > 0 for x in scales):
            raise ValueError(
                f"parameter 'scales' must be {state_dim} positive numbers (one per state "
                f"dimension), got {scales!r}"
            )
        if not (isinstance(width, int | float) and np.isfinite(width) and width > 0):
            raise ValueError(f"parameter 'width' must be a positive number, got {width!r}")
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


_FACTORIES = {
    "gridworld": GridOneHot,
    "pst": PSTDiscretization,
    "helicopter": HelicopterRBF,
    "rbf": RBF,
    "discrete": IndependentDiscretization,
}


def make_features(name: str, **params: Any) -> Features:
    """Features by name ("gridworld", "pst", "helicopter", "rbf"); unknown names or parameters
    raise ValueError listing the valid ones."""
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
    grid size for "gridworld", the number of UAVs for "pst", the state length for "rbf". The
    in-process runner (facts from the domain object) and the learner node (facts from the sim's
    observations and sim_info) both build their features here, so they always agree."""
    params = dict(params)
    if name == "gridworld" and grid_shape is not None:
        params.setdefault("rows", int(grid_shape[0]))
        params.setdefault("cols", int(grid_shape[1]))
    if name == "pst":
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
