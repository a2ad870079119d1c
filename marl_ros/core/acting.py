"""Acting: epsilon-greedy choice per sub-action among its legal indices, and the legal masks.

Each sub-action is chosen epsilon-greedily from its own Q_i among its legal indices. Every call
draws exactly N * (A + 1) uniforms from the given generator (N exploration coins, then one key
per index used both to break ties among the greedy indices and to pick a random legal index), so
the random stream does not depend on the values of Q.

Legal indices are an (N, A) boolean array, A the largest sub-action size: `padding_mask` marks
the indices that exist, `legal_array` turns a domain's `valid_mask()` into that array and
`LegalMasks` remembers it for a domain's cached read-only masks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np


def epsilon_greedy(
    q: np.ndarray, legal: np.ndarray, epsilon: float, rng: np.random.Generator
) -> np.ndarray:
    """One index per sub-action from q (N, A) over `legal` (N, A): with probability epsilon a
    uniformly random legal index, else a greedy one with ties broken uniformly at random. Draws
    exactly N * (A + 1) uniforms: u[i] decides exploration for sub-action i, u[N + i A + a] is
    index a's tie-break key (the candidate with the largest key wins)."""
    n, a = q.shape
    u = rng.random(n * (a + 1)).tolist()
    # N x A is a handful of numbers: plain Python loops are about twice as fast as numpy calls
    # here (this runs on every training and evaluation step). A row with a non-finite Q or no
    # legal index takes the array path, whose -inf / NaN semantics are the reference.
    q_rows, legal_rows = q.tolist(), legal.tolist()
    out = []
    for i in range(n):
        row, ok, base = q_rows[i], legal_rows[i], n + i * a
        explore = epsilon > 0.0 and u[i] < epsilon
        if not explore:
            best = -math.inf
            for j in range(a):
                if ok[j] and row[j] > best:
                    best = row[j]
            if best == -math.inf or not math.isfinite(sum(row)):
                draws = np.asarray(u[i:i + 1] + u[base:base + a])
                out.append(int(epsilon_greedy_arrays(q[i:i + 1], legal[i:i + 1], 0.0, draws)[0]))
                continue
        best_key, best_j = -1.0, 0  # the candidate with the largest key, the first on ties
        for j in range(a):
            if ok[j] and (explore or row[j] == best) and u[base + j] > best_key:
                best_key, best_j = u[base + j], j
        out.append(best_j)
    return np.array(out, dtype=np.intp)


def epsilon_greedy_arrays(
    q: np.ndarray, legal: np.ndarray, epsilon: float, u: np.ndarray
) -> np.ndarray:
    """`epsilon_greedy` from its uniforms `u` (..., N * (A + 1)), for q and legal (..., N, A)
    with any leading axes (e.g. one row per seed): (..., N) indices. Whole-array operations:
    the definition the plain-Python `epsilon_greedy` is tested against."""
    n, a = q.shape[-2:]
    masked = np.where(legal, q, -np.inf)
    candidates = masked == masked.max(axis=-1, keepdims=True)
    if epsilon > 0.0:
        explore = u[..., :n] < epsilon
        if explore.any():
            candidates = np.where(explore[..., None], legal, candidates)
    keys = u[..., n:].reshape(*u.shape[:-1], n, a)
    return np.argmax(np.where(candidates, keys, -1.0), axis=-1)


def padding_mask(sub_action_sizes: tuple[int, ...] | list[int]) -> np.ndarray:
    """(N, A) True where index a exists for sub-action i (A = the largest size)."""
    sizes = np.asarray(sub_action_sizes)
    return np.arange(int(sizes.max()))[None, :] < sizes[:, None]


def legal_array(
    masks: Any, sub_action_sizes: tuple[int, ...] | list[int], padding: np.ndarray | None = None
) -> np.ndarray:
    """(N, A) boolean legal indices from a domain's `valid_mask()` (N arrays of each
    sub-action's size), an (N, A) array, or None (every index legal). A sub-action with no legal
    index falls back to all of its indices (it must do something)."""
    pad = padding_mask(sub_action_sizes) if padding is None else padding
    if masks is None:
        return pad
    try:  # equal sizes (or an (N, A) array): one conversion
        legal = np.array(masks, dtype=bool)
    except ValueError:  # ragged: sub-actions of different sizes
        legal = None
    if legal is not None and legal.shape == pad.shape:
        if not pad.all():
            legal &= pad
    else:
        masks = list(masks)
        if len(masks) != pad.shape[0]:
            raise ValueError(f"expected {pad.shape[0]} legal-index masks, got {len(masks)}")
        legal = np.zeros_like(pad)
        for i, m in enumerate(masks):
            m = np.asarray(m, dtype=bool)
            if m.shape != (sub_action_sizes[i],):
                raise ValueError(
                    f"mask of sub-action {i} must have {sub_action_sizes[i]} entries, "
                    f"got shape {m.shape}"
                )
            legal[i, : m.shape[0]] = m
    if not legal.any(axis=1).all():
        empty = ~legal.any(axis=1)
        legal[empty] = pad[empty]
    return legal


class ByIdentity:
    """Results remembered by the identity of the arrays they were made from, when those are
    read-only numpy arrays: a domain's cached per-state masks, which are never changed, so the
    same arrays always give the same result. The memory holds the arrays it saw, so they stay
    alive and no other object can have their ids: a hit is the very same arrays. Bounded
    (`limit` entries: then results are made, not remembered)."""

    def __init__(self, limit: int = 4096) -> None:
        self.limit = limit
        self._memory: dict[tuple[int, ...], tuple[tuple[Any, ...], np.ndarray]] = {}

    def get(self, arrays: list[Any] | tuple[Any, ...], make: Callable[[], np.ndarray]
            ) -> np.ndarray:
        """`make()` for `arrays`, remembered; the result is read-only when `arrays` are."""
        key = tuple(map(id, arrays))
        hit = self._memory.get(key)
        if hit is not None:
            return hit[1]
        result = make()
        if arrays and all(isinstance(a, np.ndarray) and not a.flags.writeable for a in arrays):
            result.flags.writeable = False
            if len(self._memory) < self.limit:
                self._memory[key] = (tuple(arrays), result)
        return result


class LegalMasks:
    """`legal_array` for one set of sub-action sizes, remembering the results for a domain's
    read-only mask arrays (`ByIdentity`)."""

    def __init__(
        self, sub_action_sizes: tuple[int, ...] | list[int], padding: np.ndarray | None = None
    ) -> None:
        self.sizes = tuple(int(s) for s in sub_action_sizes)
        self.padding = padding_mask(self.sizes) if padding is None else padding
        self._remembered = ByIdentity()

    def __call__(self, masks: Any) -> np.ndarray:
        """The (N, A) legal array of `masks` (read-only when the masks are)."""
        if isinstance(masks, list | tuple):
            return self._remembered.get(
                masks, lambda: legal_array(masks, self.sizes, self.padding))
        return legal_array(masks, self.sizes, self.padding)


def greedy_values(q: np.ndarray, legal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first greedy legal index, its value) per row of q (..., N, A); deterministic."""
    masked = np.where(legal, q, -np.inf)
    idx = np.argmax(masked, axis=-1)
    return idx, np.take_along_axis(masked, idx[..., None], axis=-1)[..., 0]
