"""PST, persistent search and track (paper section 4.2): RLPy's PST with N UAVs, each UAV one
sub-action space {RETREAT, LOITER, ADVANCE} along BASE - REFUEL - COMMS - SURVEIL.

The transition follows RLPy's PST.step line by line (the order of the rules and of the random
draws matters for reproducing its trajectories): a part fails when its uniform draw is not above
the failure probability, as in RLPy (`u > p` keeps it running).
"""

from __future__ import annotations

import numpy as np

from sim_nodes.domain import Domain, Parameter, Substitution

BASE, REFUEL, COMMS, SURVEIL = 0, 1, 2, 3
RETREAT, LOITER, ADVANCE = 0, 1, 2
FULL_FUEL = 10
SURVEIL_REWARD = 20.0
CRASH_REWARD = -50.0
FUEL_BURN_REWARD = -1.0
LOCATION_NAMES = ("BASE", "REFUEL", "COMMS", "SURVEIL")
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


def _mask(legal: tuple[bool, bool, bool]) -> np.ndarray:
    m = np.array(legal, dtype=bool)
    m.flags.writeable = False
    return m


# One shared read-only mask per (location, fuel > 0, actuator): a lookup instead of a computation.
_MASKS = {
    (loc, has_fuel, act): _mask(legal_moves(loc, 1 if has_fuel else 0, act))
    for loc in range(4)
    for has_fuel in (False, True)
    for act in (0, 1)
}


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

    def valid_mask(self) -> list[np.ndarray]:
        """Per UAV, which of RETREAT, LOITER, ADVANCE are legal in the current state."""
        return [
            _MASKS[(loc, fuel > 0, act)]
            for loc, fuel, act in zip(self._loc, self._fuel, self._act, strict=True)
        ]

    def _transition(self, idx: list[int]):
        n = self.n_uavs
        loc, fuel, act, sens = self._loc, self._fuel, self._act, self._sens

        # Illegal sub-actions are replaced (LOITER if legal, else RETREAT) and reported.
        substituted = []
        for i in range(n):
            legal = _MASKS[(loc[i], fuel[i] > 0, act[i])]
            if not legal[idx[i]]:
                applied = LOITER if legal[LOITER] else RETREAT
                substituted.append(Substitution(i, self.sub_action_names[i], idx[i], applied))
                idx[i] = applied

        # 1. move
        new_loc = [loc[i] + idx[i] - 1 for i in range(n)]
        # 2. fuel: burned unless loitering at REFUEL or BASE (judged at the new location)
        burned = [not (idx[i] == LOITER and new_loc[i] <= REFUEL) for i in range(n)]
        new_fuel = [fuel[i] - 1 if burned[i] else fuel[i] for i in range(n)]
        # 3. failures: N actuator uniforms, then N sensor uniforms
        u = self._rng.random(2 * n).tolist()
        p_act, p_sens = self._p_act, self._p_sens
        new_act = [1 if (act[i] and u[i] > p_act) else 0 for i in range(n)]
        new_sens = [1 if (sens[i] and u[n + i] > p_sens) else 0 for i in range(n)]
        for i in range(n):
            # 4. refuel when staying at REFUEL; 5. repair when staying at BASE
            if loc[i] == REFUEL and new_loc[i] == REFUEL:
                new_fuel[i] = FULL_FUEL
            elif loc[i] == BASE and new_loc[i] == BASE:
                new_act[i] = 1
                new_sens[i] = 1
        # 6. communication and surveillance, judged in the old state
        comms = COMMS in loc
        healthy = sum(1 for i in range(n) if loc[i] == SURVEIL and sens[i])
        # 7. crash
        crashed = [new_fuel[i] <= 0 and new_loc[i] != REFUEL for i in range(n)]
        n_crashed = sum(crashed)
        terminal = n_crashed > 0

        surveil = SURVEIL_REWARD * min(1, healthy) if comms else 0.0
        n_burned = sum(burned)
        reward = surveil + (CRASH_REWARD if terminal else 0.0) + FUEL_BURN_REWARD * n_burned

        # Per-UAV shares: own fuel, an equal share of surveillance, the crash split over the
        # crashed UAVs.
        surveil_share = surveil / n
        crash_share = CRASH_REWARD / n_crashed if terminal else 0.0
        rewards = np.array(
            [
                surveil_share
                + (FUEL_BURN_REWARD if burned[i] else 0.0)
                + (crash_share if crashed[i] else 0.0)
                for i in range(n)
            ]
        )

        self._loc, self._fuel, self._act, self._sens = new_loc, new_fuel, new_act, new_sens
        return self._vector(), rewards, terminal, float(reward), tuple(substituted)

    def describe_state(self) -> str:
        """The current state in words, e.g. for a demo: one line per UAV."""
        return "; ".join(
            f"{self.sub_action_names[i]} at {LOCATION_NAMES[self._loc[i]]}, fuel {self._fuel[i]}"
            f", actuator {'ok' if self._act[i] else 'FAILED'}"
            f", sensor {'ok' if self._sens[i] else 'FAILED'}"
            for i in range(self.n_uavs)
        )
