"""Eq. 11's eigendecomposition per call, side by side in one run: LAPACK's dsyev through scipy
(`native.syev`, what the exact numerics and the Python path use) against the Jacobi rotations of
the sparse numerics (`sparse.eigh_jacobi`), both called from compiled loops on the N x N Gram
matrices of a random Theta (N = 2, 3, 4, 6: PST's UAV counts and the helicopter's 3), and the
largest difference of their eigenvalues relative to the largest.

    .venv/bin/python bench/eigen.py [--calls 200000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from numba import njit

from marl_ros.core.fast.native import syev
from marl_ros.core.fast.sparse import eigh_jacobi


@njit(cache=True)
def _lapack_loop(calls, gram, values, vectors, work, ints, chars):  # noqa: ANN001, ANN202
    total = 0.0
    for _ in range(calls):
        gram[0, 0] += 1e-12  # a new matrix each call, as every update's Gram is
        syev(gram, values, vectors, work, ints, chars)
        total += values[0]
    return total


@njit(cache=True)
def _jacobi_loop(calls, gram, values, vectors, work):  # noqa: ANN001, ANN202
    total = 0.0
    for _ in range(calls):
        gram[0, 0] += 1e-12
        eigh_jacobi(gram, values, vectors, work)
        total += values[0]
    return total


def _per_call(loop, arrays: tuple, calls: int) -> float:  # noqa: ANN001
    """Microseconds per call of one of the compiled loops above."""
    started = time.perf_counter()
    loop(calls, *arrays)
    return (time.perf_counter() - started) / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=200_000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'N':>2} {'dsyev us':>9} {'Jacobi us':>10} {'ratio':>6} {'eigenvalues rel. diff':>22}")
    for n in (2, 3, 4, 6):
        theta = rng.standard_normal((400, n))
        theta[:, -1] += 0.5 * theta[:, 0]  # related columns, as Eq. 11 is for
        gram = theta.T @ theta
        lapack = (gram.copy(), np.zeros(n), np.zeros(n * n), np.zeros(3 * n - 1),
                  np.zeros(3, np.int32), np.array([ord("V"), ord("U")], np.uint8))
        jacobi = (gram.copy(), np.zeros(n), np.zeros(n * n), np.zeros((n, 2 * n + 3)))
        _lapack_loop(1, *lapack)
        _jacobi_loop(1, *jacobi)
        times = {"dsyev": [], "jacobi": []}
        for _ in range(args.rounds):  # alternating, so that the machine's load affects both
            times["dsyev"].append(_per_call(_lapack_loop, lapack, args.calls))
            times["jacobi"].append(_per_call(_jacobi_loop, jacobi, args.calls))
        a, b = min(times["dsyev"]), min(times["jacobi"])
        diff = np.abs(lapack[1] - jacobi[1]).max() / np.abs(lapack[1]).max()
        print(f"{n:>2} {a:>9.2f} {b:>10.2f} {a / b:>6.1f} {diff:>22.1e}")


if __name__ == "__main__":
    main()
