"""A reference controller for the helicopter (not a learner): an LQR on the simulator, linearized
at hover. It tells what a good controller gets (the ceiling of the learning curves) and whether
the learners' discrete control levels can hover at all.

    python -m marl_ros.experiments.lqr --seeds 20 --noise 1.0

Steps:

1. Trim: hover at the origin is not the all-zero state. The tail rotor pushes sideways
   (-0.54 m/s^2 in body axes), so the helicopter holds still only rolled by
   asin(0.54 / 9.81) = 3.2 degrees (qx = 0.0275), with the collective carrying the rest of
   gravity (sqrt(9.81^2 - 0.54^2) / 42.15 = 0.2324) and the cyclic and rudder at 0. `find_trim`
   finds this fixed point of the one-step map by least squares (quaternion vector part and the
   four controls as unknowns) and agrees with these closed forms (tested to 1e-9).
2. Linearization: central finite differences of the noise-free one-step map (one control step,
   0.1 s) around the trim, on the 12 observable entries (the quaternion's w follows from its
   vector part, which is in the state) and the 4 controls: x' - x* = A (x - x*) + B (u - u*).
3. LQR: `scipy.linalg.solve_discrete_are` with the reward's weights, Q = 1 on the first nine
   entries and on qx, qy (the reward is -(sum of squares of the first nine) - qx^2 - qy^2),
   R = `control_cost` * I (the reward has no control cost; a small R keeps the Riccati equation
   well posed: returns change by under 1 % from 1e-4 to 1e-1). qz (the heading) is not in the
   reward and, with the rudder held at 0, not controllable, and the Riccati equation needs a
   stabilizable and detectable pair, so the design uses the other 11 entries and the gain
   ignores qz. u = u* - K (x - x*), clipped to [-2, 2] like the domain's controls.

Two ways to fly it, both with the domain's own dynamics and gust noise:

- continuous: `ContinuousHelicopter`, the domain with its control mapping replaced by given
  physical controls (`step_controls`);
- discrete: the learners' domain (`Helicopter`, 3 sub-actions, rudder 0), each sub-action's
  index the level nearest to the LQR's control for it.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from marl_ros.sims.domain import StepResult
from marl_ros.sims.helicopter import (
    CONTROL_COEFFS,
    CONTROL_LIMIT,
    CONTROL_NAMES,
    GRAVITY,
    Helicopter,
)

N_STATE = 12
N_CONTROL = 4
QZ = 11  # the heading entry of the state, left out of the design (see the module docstring)
DESIGN_ENTRIES = tuple(k for k in range(N_STATE) if k != QZ)
FINITE_DIFFERENCE_STEP = 1e-6
DEFAULT_CONTROL_COST = 1e-3
# the reward's terms, for the cost breakdown: state entries summed in each
COST_TERMS = {"position": (0, 1, 2), "velocity": (3, 4, 5), "angular rate": (6, 7, 8),
              "tilt": (9, 10)}


class ContinuousHelicopter(Helicopter):
    """The helicopter domain stepped with physical controls (aileron, elevator, rudder,
    collective), each clipped to [-2, 2], instead of level indices: the same dynamics, gusts,
    rewards and termination, only the control mapping differs."""

    def __init__(self, *, noise_level: float = 1.0) -> None:
        super().__init__(noise_level=noise_level, heading=False)
        self._requested = [0.0] * N_CONTROL

    def _controls_for(self, idx: list[int]) -> list[float]:
        # the domain calls this with the step's indices; here they are placeholders
        return [min(CONTROL_LIMIT, max(-CONTROL_LIMIT, c)) for c in self._requested]

    def step_controls(self, controls: Sequence[float]) -> StepResult:
        """One control step with the physical `controls` (4 values, clipped to [-2, 2])."""
        values = [float(c) for c in controls]
        if len(values) != N_CONTROL or not all(math.isfinite(c) for c in values):
            raise ValueError(f"controls must be {N_CONTROL} finite numbers "
                             f"({', '.join(CONTROL_NAMES)}), got {controls!r}")
        self._requested = values
        return self.step([0] * self.n_sub_actions)

    def place(self, state: Sequence[float]) -> None:
        """Start a fresh step from `state` (12 observable entries; the quaternion's w from
        its vector part, no gusts): the domain's own restore, with edited physics."""
        s = [float(v) for v in state]
        vector = s[9:12]
        w = math.sqrt(1.0 - sum(v * v for v in vector))
        snap = self.snapshot()
        snap.update(steps=0, done=False, started=True)
        snap["physics"] = {"state": s, "quaternion": [w, *vector], "gusts": [0.0] * 6, "t": 0,
                           "controls": [0.0] * N_CONTROL}
        self.restore(snap)


def one_step(state: np.ndarray, controls: np.ndarray, env: ContinuousHelicopter | None = None
             ) -> np.ndarray:
    """The noise-free one-step map: the state after one control step from `state` with
    `controls` (with `env` given, on that noise-free domain)."""
    env = env if env is not None else ContinuousHelicopter(noise_level=0.0)
    if env.noise_level != 0.0:
        raise ValueError("the one-step map is taken without noise (noise_level 0)")
    env.place(state)
    return env.step_controls(controls).state


@dataclass(frozen=True)
class Trim:
    """The hover fixed point: state x* (origin, at rest, rolled against the tail rotor) and
    controls u* with one_step(x*, u*) = x*; `residual` is max |one_step(x*, u*) - x*|."""

    state: np.ndarray
    controls: np.ndarray
    residual: float


def find_trim() -> Trim:
    """The controls and attitude that hold the helicopter still at the origin, heading 0 (any
    heading hovers alike): least squares on the one-step residual over (qx, qy, aileron,
    elevator, rudder, collective)."""
    env = ContinuousHelicopter(noise_level=0.0)

    def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        state = np.zeros(N_STATE)
        state[9:11] = z[:2]
        return state, z[2:]

    def residual(z: np.ndarray) -> np.ndarray:
        state, controls = unpack(z)
        return one_step(state, controls, env) - state

    # start: level, collective carrying gravity alone
    start = np.array([0.0, 0.0, 0.0, 0.0, 0.0, GRAVITY / -CONTROL_COEFFS[3]])
    fit = scipy.optimize.least_squares(residual, start, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    state, controls = unpack(fit.x)
    return Trim(state, controls, float(np.max(np.abs(residual(fit.x)))))


def linearize(trim: Trim, step: float = FINITE_DIFFERENCE_STEP) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the noise-free one-step map at `trim` by central differences:
    x' - x* ~ A (x - x*) + B (u - u*), A 12 x 12, B 12 x 4."""
    env = ContinuousHelicopter(noise_level=0.0)
    a = np.zeros((N_STATE, N_STATE))
    b = np.zeros((N_STATE, N_CONTROL))
    for j in range(N_STATE):
        d = np.zeros(N_STATE)
        d[j] = step
        a[:, j] = (one_step(trim.state + d, trim.controls, env)
                   - one_step(trim.state - d, trim.controls, env)) / (2.0 * step)
    for j in range(N_CONTROL):
        d = np.zeros(N_CONTROL)
        d[j] = step
        b[:, j] = (one_step(trim.state, trim.controls + d, env)
                   - one_step(trim.state, trim.controls - d, env)) / (2.0 * step)
    return a, b


@dataclass(frozen=True)
class LQRController:
    """u = u* - K (x - x*), clipped to [-2, 2]; `controls` are the indices (into aileron,
    elevator, rudder, collective) the design could use, the others stay at their trim."""

    trim: Trim
    gain: np.ndarray  # 4 x 12
    controls: tuple[int, ...]

    def __call__(self, state: np.ndarray) -> np.ndarray:
        """The physical controls for `state`."""
        u = self.trim.controls - self.gain @ (np.asarray(state, dtype=float) - self.trim.state)
        return np.clip(u, -CONTROL_LIMIT, CONTROL_LIMIT)


def design_lqr(
    controls: Sequence[str] = CONTROL_NAMES,
    control_cost: float = DEFAULT_CONTROL_COST,
    trim: Trim | None = None,
    model: tuple[np.ndarray, np.ndarray] | None = None,
) -> LQRController:
    """The infinite-horizon discrete LQR with the reward's state weights (Eq. of the module
    docstring) using the named `controls` only (e.g. without the rudder)."""
    unknown = [c for c in controls if c not in CONTROL_NAMES]
    if unknown or not controls:
        raise ValueError(f"controls must be some of {', '.join(CONTROL_NAMES)}, got {controls!r}")
    if not control_cost > 0.0:
        raise ValueError(f"control_cost must be > 0, got {control_cost!r}")
    trim = trim if trim is not None else find_trim()
    a, b = model if model is not None else linearize(trim)
    used = tuple(sorted(CONTROL_NAMES.index(c) for c in controls))
    keep = list(DESIGN_ENTRIES)
    a_d, b_d = a[np.ix_(keep, keep)], b[np.ix_(keep, used)]
    q = np.eye(len(keep))  # first nine entries, qx and qy: weight 1 each, as in the reward
    r = control_cost * np.eye(len(used))
    p = scipy.linalg.solve_discrete_are(a_d, b_d, q, r)
    k_d = np.linalg.solve(r + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
    gain = np.zeros((N_CONTROL, N_STATE))
    gain[np.ix_(used, keep)] = k_d
    return LQRController(trim, gain, used)


def closed_loop_radius(controller: LQRController, model: tuple[np.ndarray, np.ndarray]) -> float:
    """The spectral radius of A - B K on the designed entries (< 1: locally stable)."""
    a, b = model
    keep = list(DESIGN_ENTRIES)
    closed = (a - b @ controller.gain)[np.ix_(keep, keep)]
    return float(np.max(np.abs(np.linalg.eigvals(closed))))


# ----- the learners' discrete levels -------------------------------------------------------------


def sub_action_controls(env: Helicopter) -> list[int]:
    """For each sub-action of `env`, the physical control it drives (read off the domain's
    public `control_vector`: the one entry that changes with the sub-action's index)."""
    base = [0] * env.n_sub_actions
    driven = []
    for k, size in enumerate(env.sub_action_sizes):
        changes = set()
        for i in range(size):
            idx = list(base)
            idx[k] = i
            changed = np.flatnonzero(env.control_vector(idx) != env.control_vector(base))
            changes.update(int(c) for c in changed)
        if len(changes) != 1:
            raise ValueError(f"sub-action {env.sub_action_names[k]!r} drives controls {changes}")
        driven.append(changes.pop())
    return driven


def nearest_levels(env: Helicopter, controls: np.ndarray, driven: Sequence[int]) -> list[int]:
    """Per sub-action, the index of the level nearest to the control it drives."""
    return [int(np.argmin(np.abs(np.asarray(levels) - controls[c])))
            for levels, c in zip(env.levels, driven, strict=True)]


# ----- flying it ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Episode:
    """One episode of a controller: its return (sum of the rewards), length, whether it reached
    the episode cap, the mean square of each state entry over the non-terminal steps (the
    reward's terms are the first eleven), the largest |control| applied and, on the discrete
    levels, the fraction of steps at each level per sub-action."""

    seed: int
    episode_return: float
    length: int
    reached_cap: bool
    mean_squares: np.ndarray
    max_abs_control: float
    level_fractions: tuple[tuple[float, ...], ...] = ()


def fly(controller: LQRController, seed: int, noise_level: float = 1.0, discrete: bool = False,
        max_steps: int | None = None) -> Episode:
    """One episode from the domain's start state (reset with `seed`): with `discrete`, on the
    learners' domain with each sub-action at the level nearest to the LQR's control (rudder 0);
    otherwise with the LQR's continuous controls."""
    env: Helicopter = (Helicopter(noise_level=noise_level) if discrete
                       else ContinuousHelicopter(noise_level=noise_level))
    driven = sub_action_controls(env) if discrete else []
    counts = [np.zeros(size) for size in env.sub_action_sizes]
    cap = env.episode_cap if max_steps is None else min(int(max_steps), env.episode_cap)
    state = env.reset(seed=int(seed))
    total, steps, largest = 0.0, 0, 0.0
    squares = np.zeros(N_STATE)
    while True:
        u = controller(state)
        if discrete:
            indices = nearest_levels(env, u, driven)
            for k, i in enumerate(indices):
                counts[k][i] += 1
            result = env.step(indices)
        else:
            result = env.step_controls(u)
        largest = max(largest, float(np.max(np.abs(env.controls))))
        total += result.reward
        steps += 1
        if not result.terminal:
            squares += result.state**2
        if result.terminal or result.truncated or steps >= cap:
            break
        state = result.state
    kept = max(steps - int(result.terminal), 1)
    fractions = tuple(tuple(float(c) for c in count / steps) for count in counts) if discrete \
        else ()
    return Episode(int(seed), total, steps, steps >= env.episode_cap and not result.terminal,
                   squares / kept, largest, fractions)


def summarize(episodes: Sequence[Episode]) -> dict[str, float]:
    """Mean and standard deviation of the return, the hover rate (fraction reaching the cap),
    the mean length, the largest |control| and the mean per-step cost of each state entry
    (`cost_<label>`, the reward's eleven terms)."""
    returns = np.array([e.episode_return for e in episodes])
    out = {
        "episodes": float(len(episodes)),
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std(ddof=1)) if len(episodes) > 1 else 0.0,
        "hover_rate": float(np.mean([e.reached_cap for e in episodes])),
        "mean_length": float(np.mean([e.length for e in episodes])),
        "max_abs_control": float(max(e.max_abs_control for e in episodes)),
    }
    squares = np.mean([e.mean_squares for e in episodes], axis=0)
    for k in DESIGN_ENTRIES:
        out[f"cost_{Helicopter.state_labels[k]}"] = float(squares[k])
    return out


def chatter_cost(controller: LQRController, model: tuple[np.ndarray, np.ndarray]
                 ) -> dict[str, float]:
    """Per learner control, the per-step reward cost of switching every step between the two
    levels around its trim value (the fastest, so the smallest, oscillation that averages to
    the trim), in the linear model: x_k = (-1)^k y with y = -(I + A)^-1 B d, d the half gap."""
    a, b = model
    env = Helicopter(noise_level=0.0)
    q = np.diag([1.0 if k in DESIGN_ENTRIES else 0.0 for k in range(N_STATE)])
    out = {}
    for levels, c in zip(env.levels, sub_action_controls(env), strict=True):
        trim = controller.trim.controls[c]
        above = min(v for v in levels if v >= trim)
        below = max(v for v in levels if v <= trim)
        d = np.zeros(N_CONTROL)
        d[c] = 0.5 * (above - below)
        y = -np.linalg.solve(np.eye(N_STATE) + a, b @ d)
        out[CONTROL_NAMES[c]] = float(y @ q @ y)
    return out


def reference_controllers(control_cost: float = DEFAULT_CONTROL_COST
                          ) -> dict[str, tuple[LQRController, bool]]:
    """The three reference runs, name -> (controller, on the discrete levels): continuous with
    all four controls, continuous with the rudder held at 0 (the learners' controls), and the
    learners' discrete levels (the rudder-free design, each control at its nearest level)."""
    trim = find_trim()
    model = linearize(trim)
    full = design_lqr(CONTROL_NAMES, control_cost, trim, model)
    no_rudder = design_lqr(("aileron", "elevator", "collective"), control_cost, trim, model)
    return {"continuous, 4 controls": (full, False),
            "continuous, rudder 0": (no_rudder, False),
            "discrete levels, rudder 0": (no_rudder, True)}


def print_table(controllers: dict[str, tuple[LQRController, bool]], seeds: Sequence[int],
                noise_level: float) -> None:
    """Fly every controller on `seeds` and print return, hover rate, length and costs."""
    labels = [Helicopter.state_labels[k] for k in DESIGN_ENTRIES]
    print(f"noise_level {noise_level}, seeds {seeds[0]}..{seeds[-1]}, episode cap 6000")
    print(f"{'run':27s} {'return (mean +- sd)':>20s} {'hover':>5s} {'length':>6s} {'max|u|':>6s}")
    rows, fractions = {}, {}
    for name, (controller, discrete) in controllers.items():
        episodes = [fly(controller, s, noise_level, discrete) for s in seeds]
        rows[name] = row = summarize(episodes)
        if discrete:
            fractions[name] = [np.mean([e.level_fractions[k] for e in episodes], axis=0)
                               for k in range(len(episodes[0].level_fractions))]
        print(f"{name:27s} {row['mean_return']:11.2f} +- {row['std_return']:6.2f} "
              f"{row['hover_rate']:5.2f} {row['mean_length']:6.0f} {row['max_abs_control']:6.3f}")
    print("mean per-step cost of each reward term (state entry squared):")
    print(f"{'run':27s} " + " ".join(f"{lab:>7s}" for lab in labels))
    for name, row in rows.items():
        print(f"{name:27s} " + " ".join(f"{row['cost_' + lab]:7.5f}" for lab in labels))
    env = Helicopter(noise_level=0.0)
    for name, per_sub in fractions.items():
        for sub, levels, frac in zip(env.sub_action_names, env.levels, per_sub, strict=True):
            print(f"{name}: {sub} level fractions "
                  + " ".join(f"{v:+g}: {f:.3f}" for v, f in zip(levels, frac, strict=True)))


def prediction_error(trim: Trim, model: tuple[np.ndarray, np.ndarray], scale: float,
                     samples: int = 20, seed: int = 0) -> tuple[float, float]:
    """(largest one-step prediction error of the linear model, largest one-step change it
    predicts) over `samples` random states and controls within `scale` of the trim (each entry
    uniform in +-scale; the quaternion entries scaled by 0.1 to stay near level)."""
    a, b = model
    rng = np.random.default_rng(seed)
    env = ContinuousHelicopter(noise_level=0.0)
    worst, largest = 0.0, 0.0
    state_scale = np.array([1.0] * 9 + [0.1] * 3) * scale
    for _ in range(samples):
        dx = rng.uniform(-1.0, 1.0, N_STATE) * state_scale
        du = rng.uniform(-1.0, 1.0, N_CONTROL) * scale
        predicted = trim.state + a @ dx + b @ du
        actual = one_step(trim.state + dx, trim.controls + du, env)
        worst = max(worst, float(np.max(np.abs(actual - predicted))))
        largest = max(largest, float(np.max(np.abs(predicted - trim.state - dx))))
    return worst, largest


def main(argv: Sequence[str] | None = None) -> None:
    """Print the trim, the linear model's accuracy and stability, the chatter estimate of the
    discrete levels and the reference table."""
    parser = argparse.ArgumentParser(prog="python -m marl_ros.experiments.lqr",
                                     description="LQR reference controller for the helicopter")
    parser.add_argument("--seeds", type=int, default=20, help="episodes, on seeds 0..N-1")
    parser.add_argument("--noise", type=float, default=1.0, help="noise_level of the runs")
    parser.add_argument("--control-cost", type=float, default=DEFAULT_CONTROL_COST,
                        help="R = control_cost * I")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    trim = find_trim()
    model = linearize(trim)
    print(f"trim: qx {trim.state[9]:.6f} qy {trim.state[10]:.1e} controls "
          + " ".join(f"{n} {u:.6f}" for n, u in zip(CONTROL_NAMES, trim.controls, strict=True))
          + f" (one-step residual {trim.residual:.1e})")
    for scale in (0.01, 0.1):
        worst, largest = prediction_error(trim, model, scale)
        print(f"linear one-step prediction within {scale} of trim: max error {worst:.2e} "
              f"(max predicted change {largest:.2e})")
    controllers = reference_controllers(args.control_cost)
    for name, (controller, _) in controllers.items():
        radius = closed_loop_radius(controller, model)
        print(f"{name}: closed-loop spectral radius {radius:.4f}")
    no_rudder = controllers["discrete levels, rudder 0"][0]
    chatter = chatter_cost(no_rudder, model)
    print("per-step cost of switching every step between the two levels around the trim: "
          + ", ".join(f"{c} {v:.5f}" for c, v in chatter.items())
          + f"; sum {sum(chatter.values()):.5f} (x 6000 = {6000 * sum(chatter.values()):.1f})")
    print_table(controllers, list(range(args.seeds)), args.noise)


if __name__ == "__main__":
    main()
