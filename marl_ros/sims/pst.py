"""PST, persistent search and track (paper section 4.2): RLPy's PST with N UAVs, each UAV one
sub-action space {RETREAT, LOITER, ADVANCE} along BASE - REFUEL - COMMS - SURVEIL.

The transition follows RLPy's PST.step line by line (the order of the rules and of the random
draws matters for reproducing its trajectories): a part fails when its uniform draw is not above
the failure probability, as in RLPy (`u > p` keeps it running).
"""

from __future__ import annotations

import numpy as np

from marl_ros.sims.domain import Domain, Parameter, Substitution, physics_field

BASE, REFUEL, COMMS, SURVEIL = 0, 1, 2, 3
RETREAT, LOITER, ADVANCE = 0, 1, 2
FULL_FUEL = 10
SURVEIL_REWARD = 20.0
CRASH_REWARD = -50.0
FUEL_BURN_REWARD = -1.0
MAX_UAVS = 16


def legal_moves(loc: int, fuel: int, actuator: int) -> tuple[bool, bool, bool]:
    """(RETREAT, LOITER, ADVANCE) legality of one UAV, in RLPy's order of checks."""
    loiter = actuator == 1 or loc == REFUEL or loc == BASE
    advance = retreat = False
    if fuel > 0:
        advance = loc != SURVEIL and actuator == 1
        retreat = loc != BASE
    elif not loiter:
        loiter = True  # a crashed UAV gets a dummy action
    return retreat, loiter, advance


def _key(loc: int, fuel: int, actuator: int) -> int:
    """Legality depends only on (location, fuel > 0, actuator): a small integer key."""
    return 4 * loc + (2 if fuel > 0 else 0) + (1 if actuator else 0)


def _mask(legal: tuple[bool, bool, bool]) -> np.ndarray:
    m = np.array(legal, dtype=bool)
    m.flags.writeable = False
    return m


# Lookups instead of computations: legality as tuples (to check) and shared read-only masks.
_LEGAL = [legal_moves(key // 4, (key // 2) % 2, key % 2) for key in range(16)]
_MASKS = [_mask(legal) for legal in _LEGAL]


class PST(Domain):
    """N UAVs keep a target under surveillance while a teammate relays communication."""

    name = "pst"
    description = (
        "UAVs fly BASE-REFUEL-COMMS-SURVEIL: +20 while one with a working sensor watches the "
        "target and one relays at COMMS, -1 per unit of fuel, -50 when one runs dry; parts fail "
        "at random and are repaired at BASE"
    )
    PARAMETERS = (
        Parameter("n_uavs", int, 3, "number of UAVs (one sub-action each)", 1, MAX_UAVS),
        Parameter("p_actuator_fail", float, 0.05,
                  "probability per step that a running actuator fails", 0.0, 1.0),
        Parameter("p_sensor_fail", float, 0.05,
                  "probability per step that a running sensor fails", 0.0, 1.0),
    )
    gamma = 0.9
    episode_cap = 1000

    def __init__(
        self, *, n_uavs: int = 3, p_actuator_fail: float = 0.05, p_sensor_fail: float = 0.05
    ) -> None:
        super().__init__(n_uavs=n_uavs, p_actuator_fail=p_actuator_fail,
                         p_sensor_fail=p_sensor_fail)
        n = self.n_uavs = self.params["n_uavs"]
        self._p_act = self.params["p_actuator_fail"]
        self._p_sens = self.params["p_sensor_fail"]
        self.sub_action_names = tuple(f"uav{i + 1}" for i in range(n))
        self.sub_action_sizes = (3,) * n
        self.sub_action_choices = (("retreat", "loiter", "advance"),) * n
        self.state_labels = tuple(
            f"uav{i + 1}_{part}" for part in ("loc", "fuel", "act", "sens") for i in range(n)
        )
        self._loc = [BASE] * n
        self._fuel = [FULL_FUEL] * n
        self._act = [1] * n
        self._sens = [1] * n

    def _vector(self) -> np.ndarray:
        return np.array(self._loc + self._fuel + self._act + self._sens, dtype=np.float64)

    def _initial_state(self) -> np.ndarray:
        n = self.n_uavs
        self._loc = [BASE] * n
        self._fuel = [FULL_FUEL] * n
        self._act = [1] * n
        self._sens = [1] * n
        return self._vector()

    def _physics(self) -> dict:
        return {"loc": list(self._loc), "fuel": list(self._fuel), "act": list(self._act),
                "sens": list(self._sens)}

    def _restore_physics(self, physics) -> np.ndarray:
        n = self.n_uavs
        parts = {}
        for key, high in (("loc", SURVEIL), ("fuel", FULL_FUEL), ("act", 1), ("sens", 1)):
            values = physics_field(physics, key, n)
            if not all(isinstance(v, int) and 0 <= v <= high for v in values):
                raise ValueError(f"snapshot physics {key!r} must be integers in 0..{high}, "
                                 f"got {values!r}")
            parts[key] = [int(v) for v in values]
        self._loc, self._fuel, self._act, self._sens = (
            parts["loc"], parts["fuel"], parts["act"], parts["sens"])
        return self._vector()

    def valid_mask(self) -> list[np.ndarray]:
        """Per UAV, which of RETREAT, LOITER, ADVANCE are legal in the current state."""
        return [
            _MASKS[_key(loc, fuel, act)]
            for loc, fuel, act in zip(self._loc, self._fuel, self._act, strict=True)
        ]

    def _transition(self, idx: list[int]):
        n = self.n_uavs
        loc, fuel, act, sens = self._loc, self._fuel, self._act, self._sens

        # Illegal sub-actions are replaced (LOITER if legal, else RETREAT) and reported.
        substituted = []
        for i in range(n):
            legal = _LEGAL[4 * loc[i] + (2 if fuel[i] > 0 else 0) + act[i]]
            if not legal[idx[i]]:
                applied = LOITER if legal[LOITER] else RETREAT
                substituted.append(Substitution(i, self.sub_action_names[i], idx[i], applied))
                idx[i] = applied

        # One pass over the UAVs; the numbered rules are the spec's, in its order.
        u = self._rng.random(2 * n).tolist()  # 3. N actuator uniforms, then N sensor uniforms
        p_act, p_sens = self._p_act, self._p_sens
        new_loc, new_fuel, new_act, new_sens = [], [], [], []
        comms = False
        healthy = 0
        n_burned = 0
        n_crashed = 0
        shares = []  # per UAV: (its fuel reward, whether it crashed)
        for i in range(n):
            old = loc[i]
            a = idx[i]
            where = old + a - 1  # 1. move
            # 2. fuel is burned unless loitering at REFUEL or BASE (judged at the new location)
            burn = not (a == LOITER and where <= REFUEL)
            f = fuel[i] - 1 if burn else fuel[i]
            # 3. a failed part stays failed; RLPy keeps a part running when u > p
            ac = 1 if (act[i] and u[i] > p_act) else 0
            se = 1 if (sens[i] and u[n + i] > p_sens) else 0
            if old == where:
                if old == REFUEL:  # 4. refuel when staying at REFUEL
                    f = FULL_FUEL
                elif old == BASE:  # 5. repair when staying at BASE
                    ac = se = 1
            # 6. communication and surveillance are judged in the old state
            if old == COMMS:
                comms = True
            elif old == SURVEIL and sens[i]:
                healthy += 1
            # 7. crash: out of fuel anywhere but REFUEL
            crash = f <= 0 and where != REFUEL
            new_loc.append(where)
            new_fuel.append(f)
            new_act.append(ac)
            new_sens.append(se)
            shares.append((FUEL_BURN_REWARD if burn else 0.0, crash))
            n_burned += burn
            n_crashed += crash
        terminal = n_crashed > 0

        surveil = SURVEIL_REWARD * min(1, healthy) if comms else 0.0
        reward = surveil + (CRASH_REWARD if terminal else 0.0) + FUEL_BURN_REWARD * n_burned

        # Per-UAV shares: own fuel, an equal share of surveillance, the crash split over the
        # crashed UAVs.
        surveil_share = surveil / n
        crash_share = CRASH_REWARD / n_crashed if terminal else 0.0
        rewards = np.array(
            [surveil_share + fuel_r + (crash_share if crash else 0.0) for fuel_r, crash in shares]
        )

        self._loc, self._fuel, self._act, self._sens = new_loc, new_fuel, new_act, new_sens
        return self._vector(), rewards, terminal, float(reward), tuple(substituted)

