"""The three domains' reset, legal indices and step, compiled: line-by-line transcriptions of
`marl_ros.sims.gridworld`, `marl_ros.sims.pst` and `marl_ros.sims.helicopter` (`_transition`,
`valid_mask`, `Domain.step`'s counter and truncation), the same floating-point operations in the
same order and the same draws from the domain's generator, so the same bits.

The core layer knows no domain: every constant comes in through the parameter tuples, which
`marl_ros.experiments.fast_runs` fills from the domain objects and their modules (one source of
truth). A domain is a pair (parameters, state): immutable scalars and arrays, and mutable arrays
(`steps` holds the episode's step counter). `sim_reset`, `sim_legal` and `sim_step` dispatch on
`AnySim.kind` at run time.

`AnySim` and `AnySimState` hold any of the three in one type (the other two slots idle, see
`any_sim`): a kernel specialized on a domain's own tuples compiles once per domain (about 50 s
each with the whole-run kernels inlined), on `AnySim` once for all three.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from marl_ros.core.fast import cache  # noqa: F401  (before the first cached function)
from marl_ros.core.fast.native import c_arrays


class GridWorldParams(NamedTuple):
    """`GridWorld`: the map and its cell codes, the noise, the rewards, the episode cap."""

    grid: np.ndarray  # (rows, cols) int64
    start_row: int
    start_col: int
    noise: float
    wall: int
    goal: int
    pit: int
    step_reward: float
    goal_reward: float
    pit_reward: float
    cap: int


class GridWorldState(NamedTuple):
    """`GridWorld`'s cell (row, col) and the episode's step counter."""

    cell: np.ndarray  # int64 (2,)
    steps: np.ndarray  # int64 (1,)


class PSTParams(NamedTuple):
    """`PST`: N UAVs, failure probabilities, rewards, legality table, episode cap."""

    n: int
    p_act: float
    p_sens: float
    full_fuel: int
    surveil_reward: float
    crash_reward: float
    fuel_burn_reward: float
    legal: np.ndarray  # (16, 3) bool: `pst._LEGAL` by `pst._key`
    cap: int


class PSTState(NamedTuple):
    """`PST`'s per-UAV location, fuel, actuator, sensor; the step counter; the draws."""

    loc: np.ndarray
    fuel: np.ndarray
    act: np.ndarray
    sens: np.ndarray
    steps: np.ndarray  # int64 (1,)
    draws: np.ndarray  # float64 (2N,)


class HelicopterParams(NamedTuple):
    """`Helicopter`: the model's constants, the control levels per sub-action, the cap."""

    noise_level: float
    gust_scale: np.ndarray  # (6,)
    levels: np.ndarray  # (n_sub, max levels)
    control_of: np.ndarray  # int64 (n_sub,): the control each sub-action drives
    heading: bool
    dt: float
    substeps: int
    gust_memory: float
    drag_vel: np.ndarray  # (3,)
    drag_ang: np.ndarray  # (3,)
    coeffs: np.ndarray  # (4,)
    tail_thrust: float
    gravity: float
    control_limit: float
    limits: np.ndarray  # (9,)
    min_qw: float
    crash_cost: float
    small_angle: float
    cap: int


class HelicopterState(NamedTuple):
    """`Helicopter`'s observable state, quaternion, gusts, controls, world position, counters."""

    s: np.ndarray  # (12,)
    q: np.ndarray  # (4,)
    gust: np.ndarray  # (6,)
    controls: np.ndarray  # (4,)
    world: np.ndarray  # (3,)
    steps: np.ndarray  # int64 (2,): the episode's step counter, the model's time counter t
    normals: np.ndarray  # (6,)


class AnySim(NamedTuple):
    """Any domain's parameters in one type: `kind` says which slot is the domain's."""

    kind: int  # GRIDWORLD, PST or HELICOPTER
    gridworld: GridWorldParams
    pst: PSTParams
    helicopter: HelicopterParams


class AnySimState(NamedTuple):
    """The state of the domain of an `AnySim`, in its kind's slot."""

    gridworld: GridWorldState
    pst: PSTState
    helicopter: HelicopterState


GRIDWORLD, PST, HELICOPTER = range(3)
_KINDS = (GridWorldParams, PSTParams, HelicopterParams)


def _idle() -> tuple[tuple, tuple]:
    """Parameters and states of the right types for the slots a domain leaves idle (never run:
    `kind` never selects them)."""
    z, zi = np.zeros, (lambda *shape: np.zeros(shape, np.int64))
    params = (GridWorldParams(zi(0, 0), 0, 0, 0.0, 0, 0, 0, 0.0, 0.0, 0.0, 0),
              PSTParams(0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, np.zeros((0, 0), np.bool_), 0),
              HelicopterParams(0.0, z(0), z((0, 0)), zi(0), False, 0.0, 0, 0.0, z(0), z(0),
                               z(0), 0.0, 0.0, 0.0, z(0), 0.0, 0.0, 0.0, 0))
    states = (GridWorldState(zi(0), zi(0)), PSTState(zi(0), zi(0), zi(0), zi(0), zi(0), z(0)),
              HelicopterState(z(0), z(0), z(0), z(0), z(0), zi(0), z(0)))
    return params, states


def any_sim(params: NamedTuple, state: NamedTuple) -> tuple[AnySim, AnySimState]:
    """A domain's (parameters, state) as an (`AnySim`, `AnySimState`)."""
    kind = _KINDS.index(type(params))
    idle_params, idle_states = _idle()
    slots_p, slots_s = list(idle_params), list(idle_states)
    slots_p[kind], slots_s[kind] = c_arrays(params), c_arrays(state)
    return AnySim(kind, *slots_p), AnySimState(*slots_s)


# ----- GridWorld ----------------------------------------------------------------------------


@njit(cache=True)
def gridworld_reset(p, st, obs):
    """`GridWorld.reset`'s physics (no draw)."""
    st.cell[0] = p.start_row
    st.cell[1] = p.start_col
    st.steps[0] = 0
    obs[0] = float(p.start_row)
    obs[1] = float(p.start_col)


@njit(cache=True)
def gridworld_step(p, st, rng, actions, obs, rewards):
    """`GridWorld._transition`: one uniform every step, then the random move if it fires."""
    dr = actions[0] - 1
    dc = actions[1] - 1
    if rng.random() < p.noise:
        k = rng.integers(0, 9)
        dr = k // 3 - 1
        dc = k % 3 - 1
    r = st.cell[0] + dr
    c = st.cell[1] + dc
    rows, cols = p.grid.shape
    if 0 <= r < rows and 0 <= c < cols and p.grid[r, c] != p.wall:
        st.cell[0] = r
        st.cell[1] = c
    cell = p.grid[st.cell[0], st.cell[1]]
    if cell == p.goal:
        reward, terminal = p.goal_reward, True
    elif cell == p.pit:
        reward, terminal = p.pit_reward, True
    else:
        reward, terminal = p.step_reward, False
    half = reward / 2.0
    rewards[0] = half
    rewards[1] = half
    obs[0] = float(st.cell[0])
    obs[1] = float(st.cell[1])
    return terminal, reward


@njit(cache=True)
def gridworld_legal(p, st, legal):
    """Every index is legal (`Domain.valid_mask`'s default)."""
    legal[:, :] = True


# ----- PST ----------------------------------------------------------------------------------


@njit(cache=True)
def _pst_key(loc, fuel, act):
    return 4 * loc + (2 if fuel > 0 else 0) + (1 if act else 0)


@njit(cache=True)
def pst_reset(p, st, obs):
    """`PST._initial_state`: every UAV at BASE with full fuel and working parts."""
    st.loc[:] = 0
    st.fuel[:] = p.full_fuel
    st.act[:] = 1
    st.sens[:] = 1
    st.steps[0] = 0
    _pst_vector(p, st, obs)


@njit(cache=True)
def _pst_vector(p, st, obs):
    n = p.n
    for i in range(n):
        obs[i] = float(st.loc[i])
        obs[n + i] = float(st.fuel[i])
        obs[2 * n + i] = float(st.act[i])
        obs[3 * n + i] = float(st.sens[i])


@njit(cache=True)
def pst_legal(p, st, legal):
    """`PST.valid_mask`: per UAV the legality of RETREAT, LOITER, ADVANCE."""
    for i in range(p.n):
        row = p.legal[_pst_key(st.loc[i], st.fuel[i], st.act[i])]
        for j in range(3):
            legal[i, j] = row[j]


@njit(cache=True)
def pst_step(p, st, rng, actions, obs, rewards):
    """`PST._transition` (illegal sub-actions replaced by LOITER if legal, else RETREAT)."""
    n = p.n
    loc, fuel, act, sens = st.loc, st.fuel, st.act, st.sens
    for k in range(2 * n):  # N actuator uniforms, then N sensor uniforms
        st.draws[k] = rng.random()
    comms = False
    healthy = n_burned = n_crashed = 0
    for i in range(n):
        legal = p.legal[_pst_key(loc[i], fuel[i], act[i])]
        a = actions[i]
        if not legal[a]:
            a = 1 if legal[1] else 0
        old = loc[i]
        where = old + a - 1  # 1. move
        burn = not (a == 1 and where <= 1)  # 2. no burn loitering at REFUEL or BASE
        f = fuel[i] - 1 if burn else fuel[i]
        ac = 1 if (act[i] and st.draws[i] > p.p_act) else 0  # 3. failures
        se = 1 if (sens[i] and st.draws[n + i] > p.p_sens) else 0
        if old == where:
            if old == 1:  # 4. refuel at REFUEL
                f = p.full_fuel
            elif old == 0:  # 5. repair at BASE
                ac = se = 1
        if old == 2:  # 6. judged in the old state
            comms = True
        elif old == 3 and sens[i]:
            healthy += 1
        crash = f <= 0 and where != 1  # 7. crash
        loc[i], fuel[i], act[i], sens[i] = where, f, ac, se
        rewards[i] = p.fuel_burn_reward if burn else 0.0  # the UAV's fuel share, for now
        obs[i] = 1.0 if crash else 0.0  # crash flags, until the state is written
        n_burned += burn
        n_crashed += crash
    terminal = n_crashed > 0
    surveil = p.surveil_reward * min(1, healthy) if comms else 0.0
    reward = surveil + (p.crash_reward if terminal else 0.0) + p.fuel_burn_reward * n_burned
    surveil_share = surveil / n
    crash_share = p.crash_reward / n_crashed if terminal else 0.0
    for i in range(n):
        rewards[i] = surveil_share + rewards[i] + (crash_share if obs[i] == 1.0 else 0.0)
    _pst_vector(p, st, obs)
    return terminal, float(reward)


# ----- helicopter ---------------------------------------------------------------------------


@njit(cache=True)
def helicopter_reset(p, st, obs):
    """`Helicopter._reset_physics`: level hover at the origin, no gusts."""
    st.s[:] = 0.0
    st.q[:] = 0.0
    st.q[0] = 1.0
    st.gust[:] = 0.0
    st.controls[:] = 0.0
    st.world[:] = 0.0
    st.steps[:] = 0
    obs[:] = 0.0


@njit(cache=True)
def helicopter_legal(p, st, legal):
    """Every index is legal."""
    legal[:, :] = True


@njit(cache=True)
def _rotation(qw, qx, qy, qz):
    """`helicopter._rotation`: R(q), row-major."""
    ww, xx, yy, zz = qw * qw, qx * qx, qy * qy, qz * qz
    xy, zw, xz, yw, yz, xw = qx * qy, qz * qw, qx * qz, qy * qw, qy * qz, qx * qw
    return (
        ww + xx - yy - zz, 2.0 * (xy - zw), 2.0 * (xz + yw),
        2.0 * (xy + zw), ww - xx + yy - zz, 2.0 * (yz - xw),
        2.0 * (xz - yw), 2.0 * (yz + xw), ww - xx - yy + zz,
    )


@njit(cache=True)
def _helicopter_inputs(p, st, rng, actions):
    """Controls of the composite action and the gusts of this control step."""
    c = st.controls
    c[:] = 0.0
    limit = p.control_limit
    for k in range(actions.shape[0]):
        x = p.levels[k, actions[k]]
        c[p.control_of[k]] = -limit if x < -limit else limit if x > limit else x
    if p.noise_level > 0.0:
        for k in range(6):
            st.normals[k] = rng.standard_normal()
        for k in range(6):
            st.gust[k] = p.gust_memory * st.gust[k] + p.gust_scale[k] * st.normals[k]


@njit(cache=True)
def helicopter_step(p, st, rng, actions, obs, rewards):
    """`Helicopter._transition`: ten Euler sub-steps, then the reward and termination."""
    _helicopter_inputs(p, st, rng, actions)
    s, c, g = st.s, st.controls, st.gust
    qw, qx, qy, qz = st.q[0], st.q[1], st.q[2], st.q[3]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(qw, qx, qy, qz)
    ex, ey, ez = -s[0], -s[1], -s[2]
    px = r00 * ex + r10 * ey + r20 * ez
    py = r01 * ex + r11 * ey + r21 * ez
    pz = r02 * ex + r12 * ey + r22 * ez
    ub, vb, wb = s[3], s[4], s[5]
    vx = r00 * ub + r10 * vb + r20 * wb
    vy = r01 * ub + r11 * vb + r21 * wb
    vz = r02 * ub + r12 * vb + r22 * wb
    forces = (g[0], p.tail_thrust + g[1], p.coeffs[3] * c[3] + g[2])
    torques = (p.coeffs[0] * c[0] + g[3], p.coeffs[1] * c[1] + g[4], p.coeffs[2] * c[2] + g[5])
    pos, vel, q, w = _helicopter_substeps(p, (px, py, pz), (vx, vy, vz), (qw, qx, qy, qz),
                                          (s[6], s[7], s[8]), forces, torques)
    px, py, pz = pos
    vx, vy, vz = vel
    qw, qx, qy, qz = q
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(qw, qx, qy, qz)
    s[0] = -(r00 * px + r01 * py + r02 * pz)
    s[1] = -(r10 * px + r11 * py + r12 * pz)
    s[2] = -(r20 * px + r21 * py + r22 * pz)
    s[3] = r00 * vx + r01 * vy + r02 * vz
    s[4] = r10 * vx + r11 * vy + r12 * vz
    s[5] = r20 * vx + r21 * vy + r22 * vz
    s[6], s[7], s[8] = w
    s[9], s[10], s[11] = qx, qy, qz
    st.q[0], st.q[1], st.q[2], st.q[3] = qw, qx, qy, qz
    st.world[0], st.world[1], st.world[2] = px, py, pz
    st.steps[1] += 1
    obs[:] = s
    return _helicopter_reward(p, st, qw, rewards)


@njit(cache=True)
def _helicopter_substeps(p, pos, vel, q, w, forces, torques):
    """The ten Euler sub-steps of `Helicopter._transition` (same expressions, same order)."""
    px, py, pz = pos
    vx, vy, vz = vel
    qw, qx, qy, qz = q
    wp, wq, wr = w
    fx, fy, fz = forces
    kp, kq, kr = torques
    dvx, dvy, dvz = p.drag_vel[0], p.drag_vel[1], p.drag_vel[2]
    dap, daq, dar = p.drag_ang[0], p.drag_ang[1], p.drag_ang[2]
    dt = p.dt
    for _ in range(p.substeps):
        px += dt * vx
        py += dt * vy
        pz += dt * vz
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(qw, qx, qy, qz)
        ax = fx - dvx * (r00 * vx + r10 * vy + r20 * vz)
        ay = fy - dvy * (r01 * vx + r11 * vy + r21 * vz)
        az = fz - dvz * (r02 * vx + r12 * vy + r22 * vz)
        vx += dt * (r00 * ax + r01 * ay + r02 * az)
        vy += dt * (r10 * ax + r11 * ay + r12 * az)
        vz += dt * (r20 * ax + r21 * ay + r22 * az + p.gravity)
        tx = dt * wp
        ty = dt * wq
        tz = dt * wr
        norm = math.sqrt(tx * tx + ty * ty + tz * tz)
        dw = math.cos(0.5 * norm)
        if norm > p.small_angle:
            k = math.sin(0.5 * norm) / norm
            tx *= k
            ty *= k
            tz *= k
        qw, qx, qy, qz = (
            qw * dw - qx * tx - qy * ty - qz * tz,
            qw * tx + qx * dw + qy * tz - qz * ty,
            qw * ty - qx * tz + qy * dw + qz * tx,
            qw * tz + qx * ty - qy * tx + qz * dw,
        )
        wp += dt * (kp - dap * wp)
        wq += dt * (kq - daq * wq)
        wr += dt * (kr - dar * wr)
    return (px, py, pz), (vx, vy, vz), (qw, qx, qy, qz), (wp, wq, wr)


@njit(cache=True)
def _helicopter_reward(p, st, qw, rewards):
    """Termination (`terminal_reason`) and the per-sub-action costs."""
    s = st.s
    n_sub = rewards.shape[0]
    terminal = abs(qw) < p.min_qw
    for k in range(9):
        if abs(s[k]) > p.limits[k]:
            terminal = True
    if terminal:
        reward = -p.crash_cost * (p.cap - st.steps[1])
        rewards[:] = reward / n_sub
        return True, reward
    forward = -(s[0] * s[0] + s[3] * s[3] + s[7] * s[7] + s[10] * s[10])
    sideways = -(s[1] * s[1] + s[4] * s[4] + s[6] * s[6] + s[9] * s[9])
    downward = -(s[2] * s[2] + s[5] * s[5])
    yaw = -(s[8] * s[8])
    reward = forward + sideways + downward + yaw
    if p.heading:
        rewards[0], rewards[1], rewards[2], rewards[3] = forward, sideways, downward, yaw
    else:
        third = yaw / 3.0
        rewards[0], rewards[1], rewards[2] = forward + third, sideways + third, downward + third
    return False, reward


# ----- dispatch ----------------------------------------------------------------------------


@njit(cache=True)
def sim_reset(p, st, obs):
    """Start an episode of an `AnySim`'s domain: the physics reset (no draw), its first
    observation into `obs`."""
    if p.kind == GRIDWORLD:
        gridworld_reset(p.gridworld, st.gridworld, obs)
    elif p.kind == PST:
        pst_reset(p.pst, st.pst, obs)
    else:
        helicopter_reset(p.helicopter, st.helicopter, obs)


@njit(cache=True)
def sim_legal(p, st, legal):
    """The domain's `valid_mask()` in the current state into the bool (N, A) `legal`."""
    if p.kind == GRIDWORLD:
        gridworld_legal(p.gridworld, st.gridworld, legal)
    elif p.kind == PST:
        pst_legal(p.pst, st.pst, legal)
    else:
        helicopter_legal(p.helicopter, st.helicopter, legal)


@njit(cache=True)
def sim_step(p, st, rng, actions, obs, rewards):
    """`Domain.step(actions)`: the next observation and per-sub-action rewards in place;
    returns (terminal, truncated, the single reward)."""
    if p.kind == GRIDWORLD:
        terminal, reward = gridworld_step(p.gridworld, st.gridworld, rng, actions, obs, rewards)
        steps, cap = st.gridworld.steps, p.gridworld.cap
    elif p.kind == PST:
        terminal, reward = pst_step(p.pst, st.pst, rng, actions, obs, rewards)
        steps, cap = st.pst.steps, p.pst.cap
    else:
        terminal, reward = helicopter_step(p.helicopter, st.helicopter, rng, actions, obs,
                                           rewards)
        steps, cap = st.helicopter.steps, p.helicopter.cap
    steps[0] += 1
    return terminal, not terminal and steps[0] >= cap, reward
