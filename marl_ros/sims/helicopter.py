"""Helicopter hover (paper section 4.3): the XCell Tempest model of Abbeel, Ganapathi and Ng
(NIPS 2006) close to hover, as in RLPy's HelicopterHover, with the composite control split into
forward (elevator), sideways (aileron) and downward (collective) sub-actions, and optionally the
rudder as a fourth (`heading=True`).

Speed: a control step is ten Euler sub-steps on 3- and 4-vectors, where numpy's per-call overhead
would dominate, so the integration is plain scalar float math: one rotation matrix per sub-step
replaces the two quaternion sandwich products (`W(v, q) = R(q)^T v`, `B(v, q) = R(q) v`, with R in
the homogeneous form that equals the sandwich also for a not-quite-unit q). It agrees with the
straightforward port (test/oracles/reference_helicopter.py) to rounding, well within 1e-9.

The control coefficients are the domain spec's [33.04, -33.32, 70.54, -42.15], as in the current
RLPy; an older RLPy release had -33.04 for the aileron.
"""

from __future__ import annotations

import math

import numpy as np

from marl_ros.sims.domain import Domain, Parameter, physics_field

DT = 0.01
SUBSTEPS = 10
GUST_MEMORY = 0.8
GUST_STD = (0.1941, 0.2975, 0.6058, 0.1508, 0.2492, 0.0734)
DRAG_VEL = (0.18, 0.43, 0.49)
DRAG_ANG = (12.78, 10.12, 8.16)
CONTROL_COEFFS = (33.04, -33.32, 70.54, -42.15)  # aileron, elevator, rudder, collective
TAIL_ROTOR_SIDE_THRUST = -0.54
GRAVITY = 9.81
CONTROL_LIMIT = 2.0
MAX_POS = 20.0
MAX_VEL = 10.0
MAX_ANG_RATE = 4.0 * math.pi
MIN_QW = math.cos(math.radians(15.0))  # |q_w| below this: more than 30 degrees from level
STATE_LIMITS = (MAX_POS,) * 3 + (MAX_VEL,) * 3 + (MAX_ANG_RATE,) * 3
CRASH_COST_PER_STEP = 3 * MAX_POS**2 + 3 * MAX_VEL**2 + 3 * MAX_ANG_RATE**2 + (1.0 - MIN_QW**2)

CYCLIC_LEVELS = (-0.2, -0.05, 0.05, 0.2)
COLLECTIVE_LEVELS = (0.0, 0.15, 0.3, 0.5)
CONTROL_NAMES = ("aileron", "elevator", "rudder", "collective")
_EPS = float(np.finfo(float).eps) * 4.0  # below this RLPy's quaternion_about_axis skips scaling


def _clip(x: float) -> float:
    return -CONTROL_LIMIT if x < -CONTROL_LIMIT else CONTROL_LIMIT if x > CONTROL_LIMIT else x


class Helicopter(Domain):
    """Hover a model helicopter at the origin: forward, sideways and downward controls."""

    name = "helicopter"
    description = (
        "keep a model helicopter (Stanford's XCell Tempest) hovering at the origin: each step "
        "sets the elevator (forward), the aileron (sideways) and the collective (downward); the "
        "cost is the squared distance from a perfect hover, and flying out of bounds ends the "
        "episode with a large penalty"
    )
    PARAMETERS = (
        Parameter("noise_level", float, 1.0, "scale of the gust noise (0: deterministic)",
                  0.0, 10.0),
        Parameter("heading", bool, False, "add the rudder as a 4th sub-action 'heading'"),
    )
    gamma = 0.95
    episode_cap = 6000

    state_labels = ("xerr", "yerr", "zerr", "u", "v", "w", "p", "q", "r", "qx", "qy", "qz")
    control_names = CONTROL_NAMES

    def __init__(self, *, noise_level: float = 1.0, heading: bool = False) -> None:
        super().__init__(noise_level=noise_level, heading=heading)
        self.noise_level = self.params["noise_level"]
        self.heading = self.params["heading"]
        names = ["forward", "sideways", "downward"]
        levels = [CYCLIC_LEVELS, CYCLIC_LEVELS, COLLECTIVE_LEVELS]
        self._control_of = [1, 0, 3]  # the control each sub-action drives
        if self.heading:
            names.append("heading")
            levels.append(CYCLIC_LEVELS)
            self._control_of.append(2)
        self.sub_action_names = tuple(names)
        self.levels: tuple[tuple[float, ...], ...] = tuple(levels)
        self.sub_action_sizes = tuple(len(lv) for lv in levels)
        self.sub_action_choices = tuple(tuple(f"{x:+g}" for x in lv) for lv in levels)
        self._gust_scale = [
            (1.0 - GUST_MEMORY) * self.noise_level * s for s in GUST_STD
        ]
        self._reset_physics()

    # ----- state ----------------------------------------------------------------------------

    def _reset_physics(self) -> None:
        self._s = [0.0] * 12  # observable state as floats
        self._q = [1.0, 0.0, 0.0, 0.0]  # orientation quaternion (w, x, y, z)
        self._gust = [0.0] * 6
        self._t = 0
        self._controls = [0.0, 0.0, 0.0, 0.0]
        self._world_pos = [0.0, 0.0, 0.0]

    def _initial_state(self) -> np.ndarray:
        self._reset_physics()
        return np.zeros(12)

    @property
    def controls(self) -> np.ndarray:
        """The physical control vector last applied: aileron, elevator, rudder, collective."""
        return np.array(self._controls)

    @property
    def quaternion(self) -> np.ndarray:
        """Orientation quaternion (w, x, y, z) of the helicopter in the world."""
        return np.array(self._q)

    @property
    def world_position(self) -> np.ndarray:
        """Position in the world frame (x north, y east, z down), metres."""
        return np.array(self._world_pos)

    @property
    def gusts(self) -> np.ndarray:
        """The six gust-noise values (hidden state)."""
        return np.array(self._gust)

    def control_vector(self, indices) -> np.ndarray:
        """The physical controls (aileron, elevator, rudder, collective) a composite action
        selects, without stepping."""
        idx = self.check_indices(indices)
        return np.array(self._controls_for(idx))

    def _controls_for(self, idx: list[int]) -> list[float]:
        c = [0.0, 0.0, 0.0, 0.0]
        for k, i in enumerate(idx):
            c[self._control_of[k]] = _clip(self.levels[k][i])
        return c

    def _physics(self) -> dict:
        return {"state": list(self._s), "quaternion": list(self._q), "gusts": list(self._gust),
                "t": self._t, "controls": list(self._controls)}

    def _restore_physics(self, physics) -> np.ndarray:
        parts = {}
        for key, n in (("state", 12), ("quaternion", 4), ("gusts", 6), ("controls", 4)):
            values = physics_field(physics, key, n)
            try:
                floats = [float(v) for v in values]
            except (TypeError, ValueError):
                floats = [math.nan]
            if not all(math.isfinite(v) for v in floats):
                raise ValueError(f"snapshot physics {key!r} must be finite numbers, got {values!r}")
            parts[key] = floats
        t = physics_field(physics, "t")
        if not isinstance(t, int) or not 0 <= t <= self.episode_cap:
            raise ValueError(f"snapshot physics 't' must be in 0..{self.episode_cap}, got {t!r}")
        s, q = parts["state"], parts["quaternion"]
        if any(abs(a - b) > 1e-12 for a, b in zip(s[9:12], q[1:4], strict=True)):
            raise ValueError("snapshot state[9:12] must equal the quaternion's vector part")
        self._s, self._q, self._gust, self._controls, self._t = (
            s, q, parts["gusts"], parts["controls"], t)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(*q)
        ex, ey, ez = -s[0], -s[1], -s[2]
        self._world_pos = [r00 * ex + r10 * ey + r20 * ez, r01 * ex + r11 * ey + r21 * ez,
                           r02 * ex + r12 * ey + r22 * ez]
        return np.array(s)

    # ----- dynamics -------------------------------------------------------------------------

    def _transition(self, idx: list[int]):
        c = self._controls_for(idx)
        self._controls = c
        s = self._s
        qw, qx, qy, qz = self._q

        # Gusts, once per control step (RLPy's expression and order of draws). Without noise
        # the draw is skipped: it could not change anything, and nothing else uses the generator.
        g = self._gust
        if self.noise_level > 0.0:
            n = self._rng.standard_normal(6).tolist()
            sc = self._gust_scale
            g = [GUST_MEMORY * g[k] + sc[k] * n[k] for k in range(6)]
            self._gust = g

        # 1. world position P = W(-s[0:3], q) and world velocity V = W(s[3:6], q)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(qw, qx, qy, qz)
        ex, ey, ez = -s[0], -s[1], -s[2]
        px = r00 * ex + r10 * ey + r20 * ez
        py = r01 * ex + r11 * ey + r21 * ez
        pz = r02 * ex + r12 * ey + r22 * ez
        ub, vb, wb = s[3], s[4], s[5]
        vx = r00 * ub + r10 * vb + r20 * wb
        vy = r01 * ub + r11 * vb + r21 * wb
        vz = r02 * ub + r12 * vb + r22 * wb
        wp, wq, wr = s[6], s[7], s[8]

        # Constant over the sub-steps: body-frame force terms and control torques.
        fx = g[0]
        fy = TAIL_ROTOR_SIDE_THRUST + g[1]
        fz = CONTROL_COEFFS[3] * c[3] + g[2]
        kp = CONTROL_COEFFS[0] * c[0] + g[3]
        kq = CONTROL_COEFFS[1] * c[1] + g[4]
        kr = CONTROL_COEFFS[2] * c[2] + g[5]
        dvx, dvy, dvz = DRAG_VEL
        dap, daq, dar = DRAG_ANG
        dt = DT
        sqrt, sin, cos = math.sqrt, math.sin, math.cos

        for _ in range(SUBSTEPS):
            px += dt * vx
            py += dt * vy
            pz += dt * vz
            # rotation matrix of q (homogeneous form, equal to the sandwich product)
            ww = qw * qw
            xx = qx * qx
            yy = qy * qy
            zz = qz * qz
            xy = qx * qy
            zw = qz * qw
            xz = qx * qz
            yw = qy * qw
            yz = qy * qz
            xw = qx * qw
            r00 = ww + xx - yy - zz
            r11 = ww - xx + yy - zz
            r22 = ww - xx - yy + zz
            r01 = 2.0 * (xy - zw)
            r10 = 2.0 * (xy + zw)
            r02 = 2.0 * (xz + yw)
            r20 = 2.0 * (xz - yw)
            r12 = 2.0 * (yz - xw)
            r21 = 2.0 * (yz + xw)
            # body acceleration from the world velocity seen in body axes, vb = W(V, q)
            ax = fx - dvx * (r00 * vx + r10 * vy + r20 * vz)
            ay = fy - dvy * (r01 * vx + r11 * vy + r21 * vz)
            az = fz - dvz * (r02 * vx + r12 * vy + r22 * vz)
            # world acceleration A = B(ab, q) plus gravity
            vx += dt * (r00 * ax + r01 * ay + r02 * az)
            vy += dt * (r10 * ax + r11 * ay + r12 * az)
            vz += dt * (r20 * ax + r21 * ay + r22 * az + GRAVITY)
            # orientation: q = q * (cos(|th|/2), sin(|th|/2) th/|th|), th = dt * w
            tx = dt * wp
            ty = dt * wq
            tz = dt * wr
            norm = sqrt(tx * tx + ty * ty + tz * tz)
            dw = cos(0.5 * norm)
            if norm > _EPS:
                k = sin(0.5 * norm) / norm
                tx *= k
                ty *= k
                tz *= k
            qw, qx, qy, qz = (
                qw * dw - qx * tx - qy * ty - qz * tz,
                qw * tx + qx * dw + qy * tz - qz * ty,
                qw * ty - qx * tz + qy * dw + qz * tx,
                qw * tz + qx * ty - qy * tx + qz * dw,
            )
            # angular rates
            wp += dt * (kp - dap * wp)
            wq += dt * (kq - daq * wq)
            wr += dt * (kr - dar * wr)

        # 4. back to body axes: s[0:3] = -B(P, q), s[3:6] = B(V, q)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(qw, qx, qy, qz)
        s = [
            -(r00 * px + r01 * py + r02 * pz),
            -(r10 * px + r11 * py + r12 * pz),
            -(r20 * px + r21 * py + r22 * pz),
            r00 * vx + r01 * vy + r02 * vz,
            r10 * vx + r11 * vy + r12 * vz,
            r20 * vx + r21 * vy + r22 * vz,
            wp, wq, wr, qx, qy, qz,
        ]
        self._s = s
        self._q = [qw, qx, qy, qz]
        self._world_pos = [px, py, pz]
        self._t += 1

        terminal = terminal_reason(s, qw) is not None
        n_sub = len(idx)
        if terminal:
            reward = -CRASH_COST_PER_STEP * (self.episode_cap - self._t)
            rewards = np.full(n_sub, reward / n_sub)
        else:
            forward = -(s[0] * s[0] + s[3] * s[3] + s[7] * s[7] + s[10] * s[10])
            sideways = -(s[1] * s[1] + s[4] * s[4] + s[6] * s[6] + s[9] * s[9])
            downward = -(s[2] * s[2] + s[5] * s[5])
            yaw = -(s[8] * s[8])
            reward = forward + sideways + downward + yaw
            if self.heading:
                rewards = np.array((forward, sideways, downward, yaw))
            else:
                third = yaw / 3.0
                rewards = np.array((forward + third, sideways + third, downward + third))
        return np.array(s), rewards, terminal, reward, ()


def terminal_reason(state, qw: float) -> str | None:
    """Why `state` (the 12 observable values) with quaternion real part `qw` is terminal:
    "position", "velocity", "angular rate" or "orientation" (more than 30 degrees from the
    start orientation); None when it is not terminal. Limits are exclusive, as in RLPy."""
    for k in range(9):
        if abs(state[k]) > STATE_LIMITS[k]:
            return ("position", "velocity", "angular rate")[k // 3]
    if abs(qw) < MIN_QW:
        return "orientation"
    return None


def _rotation(qw: float, qx: float, qy: float, qz: float) -> tuple[float, ...]:
    """R(q) with B(v, q) = R v and W(v, q) = R^T v, row-major."""
    ww, xx, yy, zz = qw * qw, qx * qx, qy * qy, qz * qz
    xy, zw, xz, yw, yz, xw = qx * qy, qz * qw, qx * qz, qy * qw, qy * qz, qx * qw
    return (
        ww + xx - yy - zz, 2.0 * (xy - zw), 2.0 * (xz + yw),
        2.0 * (xy + zw), ww - xx + yy - zz, 2.0 * (yz - xw),
        2.0 * (xz - yw), 2.0 * (yz + xw), ww - xx - yy + zz,
    )
