"""Statistics over seeds for learning curves: how fast a curve gets where it is going, speed-up
ratios with a seed bootstrap, and paired tests between methods run on the same seeds.

Definitions (used by `marl-ros reproduce` and stated in its results.md):

- final return: a run's greedy return at its last evaluation point;
- curve mean: the mean of a run's greedy returns over all its evaluation points (a normalised
  area under the curve, which rewards learning early);
- steps to reach fraction f: on the mean curve over seeds (R_0 at step 0, R_end at the last
  step), the first evaluation step at which the mean curve is at least R_0 + f (R_end - R_0),
  i.e. f of the way from the initial to the final return. This reads the same for negative
  returns. Undefined (None) when the curve does not improve (R_end <= R_0);
- speed-up of A over B: steps_B / steps_A (> 1: A gets there sooner).

Confidence intervals of means are Student-t (`marl_ros.experiments.plots.mean_ci`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from marl_ros.experiments.plots import mean_ci

__all__ = [
    "mean_ci", "steps_to_fraction", "steps_to_level", "paired_tests", "speedup_bootstrap",
]


def steps_to_level(steps: Sequence[int], curve: Sequence[float], level: float) -> int | None:
    """The first step at which `curve` is >= `level`; None if it never is."""
    for s, v in zip(steps, curve, strict=True):
        if v >= level:
            return int(s)
    return None


def steps_to_fraction(
    steps: Sequence[int], curve: Sequence[float], fraction: float
) -> int | None:
    """The first step at which `curve` is `fraction` of the way from its first to its last
    value; None when the last value is not above the first (nothing to reach)."""
    c = np.asarray(curve, dtype=float)
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    if c.size == 0 or not c[-1] > c[0]:
        return None
    return steps_to_level(steps, c, c[0] + fraction * (c[-1] - c[0]))


def paired_tests(a: Sequence[float], b: Sequence[float]) -> dict[str, float]:
    """Paired comparison of a and b over the same seeds: mean difference a - b with its 95 %
    t-interval, the paired t-test's p-value and the Wilcoxon signed-rank test's p-value (1.0
    when all differences are zero, where both tests are undefined: no evidence of a
    difference)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired samples must be two equal-length vectors, got {x.shape}, "
                         f"{y.shape}")
    d = x - y
    mean, ci = mean_ci(d)
    if d.size < 2 or np.all(d == 0):
        p_t = p_w = 1.0
    else:
        from scipy import stats as sps  # imported on first use: it costs ~0.4 s at start

        p_t = float(sps.ttest_rel(x, y).pvalue) if np.std(d) > 0 else 0.0
        p_w = float(sps.wilcoxon(x, y, zero_method="zsplit").pvalue)
    return {"mean_diff": mean, "ci95": ci, "p_ttest": p_t, "p_wilcoxon": p_w, "n": int(d.size)}


def speedup_bootstrap(
    steps: Sequence[int],
    curves: Mapping[str, np.ndarray],
    fast: str,
    slow: str,
    fraction: float,
    resamples: int,
    seed: int,
    common: bool = False,
) -> dict[str, float | int | None]:
    """Steps to reach `fraction` for methods `fast` and `slow` and their ratio slow / fast, on
    the mean curves of `curves[m]` (seeds x points, the same seeds in the same rows), with a
    95 % percentile interval of the ratio from resampling seeds (the same rows for both).

    `common=False`: each method's own initial-to-final way. `common=True`: one level for both,
    f of the way from the initial return to the worse of the two final returns."""

    def level_steps(rows: np.ndarray) -> tuple[int | None, int | None]:
        mf, ms = curves[fast][rows].mean(axis=0), curves[slow][rows].mean(axis=0)
        if not common:
            return steps_to_fraction(steps, mf, fraction), steps_to_fraction(steps, ms, fraction)
        start = 0.5 * (mf[0] + ms[0])
        end = min(mf[-1], ms[-1])
        if not end > start:
            return None, None
        level = start + fraction * (end - start)
        return steps_to_level(steps, mf, level), steps_to_level(steps, ms, level)

    n = curves[fast].shape[0]
    sf, ss = level_steps(np.arange(n))
    ratio = _ratio(sf, ss)
    rng = np.random.default_rng(seed)
    boot = []
    for _ in range(int(resamples)):
        r = _ratio(*level_steps(rng.integers(0, n, n)))
        if r is not None:
            boot.append(r)
    lo = hi = None
    if boot and ratio is not None:
        lo, hi = (float(v) for v in np.percentile(boot, [2.5, 97.5]))
    return {"steps_fast": sf, "steps_slow": ss, "ratio": ratio, "ratio_lo": lo,
            "ratio_hi": hi, "defined_resamples": len(boot), "resamples": int(resamples)}


def _ratio(steps_fast: int | None, steps_slow: int | None) -> float | None:
    if steps_fast is None or steps_slow is None:
        return None
    # A curve already at the level at step 0 needed no steps: no ratio.
    if steps_fast == 0 or steps_slow == 0:
        return None
    return steps_slow / steps_fast
