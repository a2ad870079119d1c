"""The compiled fast path of the learning core: whole training runs (domain step, features,
epsilon-greedy acting with masks, the gtd update with its regularizer step and SARSA or greedy
target, the step size schedules, reward scaling and summing, hysteresis, Eq. 11 with the eps
shift and the eigenvalue floor, the regularizer step's refresh, greedy evaluation; method
joint's inner learner in joint indices) in
numba-compiled loops, Python being called only between segments (evaluation points,
progress reports). `marl_ros.experiments.fast_runs` drives it; the Python code stays the spec of
record. `steps` has the per-transition kernels for a learner that Python drives step by step
(the learner node, through `Agent.steps`; `background` loads them in a thread).

Design (why numba, why this shape):

- One seed per compiled loop, not seed batches: the per-step work is a few hundred to a few
  ten thousand flops on arrays of 3 to 4395 entries (PST's pairwise features), so what costs
  is the per-call overhead, which a compiled loop removes entirely; batches over seeds only
  amortize it. Two processes then give two cores.
- Bit-identical to the Python path, not merely close. Greedy ties are common (Theta starts at
  0, PST's Q values share features), so any last-bit difference in Q flips a tie sooner or later
  and the trajectories part. Hence: every product calls the very BLAS/LAPACK function numpy or
  scipy calls, with numpy's arguments (`native`: numpy's OpenBLAS gemv/gemm/syrk and dsyevd,
  scipy's dsyev, numpy's AVX-512 `exp` loop; a loop in a different order, or with fused
  multiply-adds, differs in the last bit); every element-wise expression keeps the reference's
  order (the TD part skips the features that are 0: numpy adds +-0.0 there, which changes no
  entry unless it is -0.0, a case the loop detects); the random draws come from the same numpy
  Generators (numba draws from a Generator's own bit generator: `random()`,
  `standard_normal()` and `integers()` give numpy's bits and advance the Python object's
  state). `native.check()` verifies the bindings against numpy and
  scipy at start-up and the fast path is not used unless they agree.
- A run's `numerics: sparse` (paper.yaml's) gives the bits up where they cost most (`sparse`):
  Q and the TD part over the active features, the regularizer step applied lazily (Theta =
  B M + E), within 1e-12 of the exact path (or of what the run itself makes of a last-bit
  change) with the same actions on the tested runs; the ties are kept by keeping this
  update's TD part exact. The default and the learner node's steps stay exact.
- No reference counting in the loops: at each call of a compiled function, and each time an
  inlined one binds its arguments, numba takes a reference to every array of every NamedTuple
  argument (an atomic increment, and a decrement after) and prunes those pairs only in simple
  cases. Half of a PST step went there: `act`, `update` and the helpers of `update` are
  inlined (`gtd._inlined`: 145k to 180k steps/s for one PST gtd/mar seed), and the kernels
  then replace their tuples by copies whose arrays are borrowed (`native.borrowed`: the same
  data, a null meminfo, on which the reference counts do nothing; the caller holds the arrays):
  perf still found 35 % of a PST step in them, about 250 per step, before (pairwise PST
  features: plain 7.4 to 5.0 us per step, mar 12.7 to 9.7). An array taken out of a tuple
  inside a loop costs the same (`basis.tiles_phi`).
- The domains (`sims`) and features (`basis`) are transcriptions; their constants come from the
  Python modules through the parameter tuples, so there is one source of truth.
- Start-up: `njit(cache=True)` everywhere, cached in one folder per hash of the whole package,
  in the user's cache directory (`cache`): every copy of the same sources (a `colcon build`
  install too) loads what one of them compiled.
  Nothing imports numba until a fast run starts (`marl-ros --help` does not).

`available()` says whether the fast path can run here (numba importable, bindings equal to
numpy's), with the reason when it cannot.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

#: the options beyond Algorithm 4 (`td.python_only_options`) that the compiled code has too
COMPILED_OPTIONS = ("step_size", "reward_scale", "rewards", "hysteresis")


@functools.lru_cache(maxsize=1)
def unavailable_reason() -> str | None:
    """None when the fast path can run in this process, else why not (checked once)."""
    try:
        from marl_ros.core.fast import native
    except ImportError as err:
        return f"numba is not importable ({err})"
    except RuntimeError as err:  # native.NativeUnavailable
        return str(err)
    try:
        native.check()
    except native.NativeUnavailable as err:
        return str(err)
    return None


def available() -> bool:
    """Whether the compiled fast path can run in this process."""
    return unavailable_reason() is None


def options_problem(hyper: Mapping[str, Any]) -> str | None:
    """None when the compiled code has every option these TD hyper-parameters set, else
    which it lacks."""
    from marl_ros.core.td import python_only_options

    options = [option for option in python_only_options(hyper)
               if option.split("=")[0] not in COMPILED_OPTIONS]
    if options:
        return f"{', '.join(options)}: the compiled loop does not have this option"
    return None
