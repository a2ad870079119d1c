"""A straightforward port of RLPy's HelicopterHover step (numpy arrays, quaternion products in
plain Python as in RLPy's `transformations` module): the oracle that test/test_helicopter.py
checks marl_ros.sims.helicopter against, and the speed reference of bench/simulators.py.
Controls are given directly as the physical vector [aileron, elevator, rudder, collective],
which is how RLPy's composite actions are applied.
"""

from __future__ import annotations

import math

import numpy as np

_EPS = np.finfo(float).eps * 4.0


def quaternion_multiply(quaternion1, quaternion0):
    """Hamilton product quaternion1 * quaternion0, quaternions as [w, x, y, z]."""
    w0, x0, y0, z0 = quaternion0
    w1, x1, y1, z1 = quaternion1
    return np.array(
        [
            -x1 * x0 - y1 * y0 - z1 * z0 + w1 * w0,
            x1 * w0 + y1 * z0 - z1 * y0 + w1 * x0,
            -x1 * z0 + y1 * w0 + z1 * x0 + w1 * y0,
            x1 * y0 - y1 * x0 + z1 * w0 + w1 * z0,
        ],
        dtype=np.float64,
    )


def quaternion_conjugate(quaternion):
    return np.array(
        (quaternion[0], -quaternion[1], -quaternion[2], -quaternion[3]), dtype=np.float64
    )


def vector_norm(data):
    data = np.array(data, dtype=np.float64, copy=True)
    return math.sqrt(np.dot(data, data))


def quaternion_about_axis(angle, axis):
    q = np.array([0.0, axis[0], axis[1], axis[2]])
    qlen = vector_norm(q)
    if qlen > _EPS:
        q *= math.sin(angle / 2.0) / qlen
    q[0] = math.cos(angle / 2.0)
    return q


class ReferenceHelicopter:
    """RLPy's HelicopterHoverExtended: 20-entry state [pos_err(3), vel(3), ang_rate(3),
    quaternion(4), gusts(6), t]; `observable()` gives the 12 values of HelicopterHover."""

    MAX_POS = 20.0
    MAX_VEL = 10.0
    MAX_ANG_RATE = 4 * np.pi
    MIN_QW_BEFORE_HITTING_TERMINAL_STATE = np.cos(30.0 / 2.0 * np.pi / 180.0)
    wind = np.array([0.0, 0.0, 0.0])
    gust_memory = 0.8
    episode_cap = 6000
    noise_std = np.array([0.1941, 0.2975, 0.6058, 0.1508, 0.2492, 0.0734])
    drag_vel_body = np.array([0.18, 0.43, 0.49])
    drag_ang_rate = np.array([12.78, 10.12, 8.16])
    u_coeffs = np.array([33.04, -33.32, 70.54, -42.15])
    tail_rotor_side_thrust = -0.54
    dt = 0.01
    _action_bounds = np.array([[-2.0, 2.0]] * 4)
    limits = np.array([MAX_POS] * 3 + [MAX_VEL] * 3 + [MAX_ANG_RATE] * 3)

    def __init__(self, noise_level: float = 1.0) -> None:
        self.noise_level = noise_level
        self.random_state = np.random.default_rng(0)
        self.reset()

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.random_state = np.random.default_rng(seed)
        self.state = np.zeros(20)
        self.state[9] = 1.0
        return self.observable()

    def observable(self) -> np.ndarray:
        s = self.state
        return np.concatenate([s[:9], s[10:13]])

    def is_terminal(self) -> bool:
        s = self.state
        if np.any(-self.limits > s[:9]) or np.any(self.limits < s[:9]):
            return True
        return bool(np.abs(s[9]) < self.MIN_QW_BEFORE_HITTING_TERMINAL_STATE)

    def reward(self) -> float:
        s = self.state
        if self.is_terminal():
            r = -np.sum(self.limits**2)
            r -= 1.0 - self.MIN_QW_BEFORE_HITTING_TERMINAL_STATE**2
            return float(r * (self.episode_cap - s[-1]))
        return float(-np.sum(s[:9] ** 2) - np.sum(s[10:12] ** 2))

    def step(self, controls) -> tuple[float, np.ndarray, bool]:
        a = np.asarray(controls, dtype=np.float64)
        a = np.maximum(self._action_bounds[:, 0], np.minimum(a, self._action_bounds[:, 1]))
        pos, vel, ang_rate, q = self._state_in_world(self.state)
        t = self.state[-1]
        gust_noise = self.state[13:19]
        if self.noise_level > 0.0:  # (RLPy draws always; with noise 0 the draw has no effect)
            gust_noise = self.gust_memory * gust_noise + (
                1.0 - self.gust_memory
            ) * self.noise_level * self.noise_std * self.random_state.standard_normal(6)
        for _ in range(10):
            pos += self.dt * vel
            vel_body = self._in_world_coord(vel, q)
            wind_body = self._in_world_coord(self.wind, q)
            wind_body[-1] = 0.0
            acc_body = -self.drag_vel_body * (vel_body + wind_body)
            acc_body[-1] += self.u_coeffs[-1] * a[-1]
            acc_body[1] += self.tail_rotor_side_thrust
            acc_body += gust_noise[:3]
            acc = self._in_body_coord(acc_body, q)
            acc[-1] += 9.81
            vel += self.dt * acc
            tmp = self.dt * ang_rate
            qdt = quaternion_about_axis(np.linalg.norm(tmp), tmp)
            q = quaternion_multiply(q, qdt)
            ang_acc = -ang_rate * self.drag_ang_rate + self.u_coeffs[:3] * a[:3]
            ang_acc += gust_noise[3:]
            ang_rate += self.dt * ang_acc
        st = np.zeros_like(self.state)
        st[:3] = -self._in_body_coord(pos, q)
        st[3:6] = self._in_body_coord(vel, q)
        st[6:9] = ang_rate
        st[9:13] = q
        st[13:19] = gust_noise
        st[-1] = t + 1
        self.state = st.copy()
        return self.reward(), self.observable(), self.is_terminal()

    def _state_in_world(self, s):
        ang_rate = s[6:9].copy()
        q = s[9:13].copy()
        pos = self._in_world_coord(-s[:3], q)
        vel = self._in_world_coord(s[3:6], q)
        return pos, vel, ang_rate, q

    def _in_body_coord(self, p, q):
        q_pos = np.zeros(4)
        q_pos[1:] = p
        q_p = quaternion_multiply(quaternion_multiply(q, q_pos), quaternion_conjugate(q))
        return q_p[1:]

    def _in_world_coord(self, p, q):
        return self._in_body_coord(p, quaternion_conjugate(q))
