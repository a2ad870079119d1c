"""GridWorld with two sub-actions (paper section 4.1): RLPy's GridWorld with the move split into a
vertical and a horizontal component, so diagonal moves exist.

Map text format (RLPy's): rows of whitespace-separated cells, row 0 at the top;
0 empty, 1 wall, 2 start (exactly one), 3 goal (+1, terminal), 4 pit (-1, terminal).

Differences from RLPy, as the domain spec asks: the action set is the 9 composites
(vertical, horizontal) instead of 4 directions, and a noisy move is drawn uniformly from all 9
composites (RLPy draws from the non-blocked directions). With noise 0 a single-axis composite
behaves exactly like RLPy's up/down/left/right. Only the destination cell is checked, so a
diagonal move may pass between two walls that touch at a corner.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import numpy as np

from marl_ros.sims.domain import Domain, Parameter, physics_field

EMPTY, WALL, START, GOAL, PIT = 0, 1, 2, 3, 4
STEP_REWARD = -0.001
GOAL_REWARD = 1.0
PIT_REWARD = -1.0
DEFAULT_MAP = "6x9-Wall"


def shipped_maps() -> tuple[str, ...]:
    """Names of the maps that come with the package (usable as `map=` values)."""
    folder = resources.files("marl_ros.sims") / "maps"
    return tuple(sorted(p.name[:-4] for p in folder.iterdir() if p.name.endswith(".txt")))


def load_map(map_name_or_path: str | os.PathLike[str]) -> np.ndarray:
    """The map as a 2-D int array: a shipped map by name (e.g. "6x9-Wall") or a text file."""
    text, source = _read_map_text(str(map_name_or_path))
    return parse_map(text, source)


def _read_map_text(spec: str) -> tuple[str, str]:
    name = spec[:-4] if spec.endswith(".txt") else spec
    shipped = resources.files("marl_ros.sims") / "maps" / f"{name}.txt"
    if os.sep not in spec and shipped.is_file():
        return shipped.read_text(), f"map '{name}'"
    path = Path(spec)
    if not path.is_file():
        raise ValueError(
            f"parameter 'map' must name a shipped map ({', '.join(shipped_maps())}) or an "
            f"existing map file, got {spec!r}"
        )
    try:
        return path.read_text(), f"map file '{spec}'"
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"map file '{spec}' cannot be read: {err}") from None


def parse_map(text: str, source: str = "map") -> np.ndarray:
    """Parse the map text format, with errors that name the line and the problem."""
    rows: list[list[int]] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        row = []
        for tok in tokens:
            if tok not in ("0", "1", "2", "3", "4"):
                raise ValueError(
                    f"{source}, line {line_no}: cell {tok!r} is not one of 0 empty, 1 wall, "
                    "2 start, 3 goal, 4 pit"
                )
            row.append(int(tok))
        if rows and len(row) != len(rows[0]):
            raise ValueError(
                f"{source}, line {line_no}: {len(row)} cells, but the first row has "
                f"{len(rows[0])} (the map must be rectangular)"
            )
        rows.append(row)
    if not rows:
        raise ValueError(f"{source} is empty")
    grid = np.array(rows, dtype=np.int64)
    n_start = int(np.count_nonzero(grid == START))
    if n_start != 1:
        raise ValueError(f"{source} must have exactly one start cell (2), has {n_start}")
    return grid


class GridWorld(Domain):
    """Reach the goal from the start, moving one cell per step (diagonals allowed)."""

    name = "gridworld"
    description = (
        "a robot finds its way around a wall to the goal; each step it moves up/stay/down and "
        "left/stay/right at once (so diagonally too); with probability `noise` the move is random"
    )
    PARAMETERS = (
        Parameter("noise", float, 0.1, "probability that the move is replaced by a random one",
                  0.0, 1.0),
        Parameter("map", str, DEFAULT_MAP,
                  "a shipped map name (6x9-Wall) or the path of a map text file", nonempty=True),
    )
    gamma = 0.9
    episode_cap = 1000

    sub_action_names = ("vertical", "horizontal")
    sub_action_sizes = (3, 3)
    sub_action_choices = (("up", "stay", "down"), ("left", "stay", "right"))
    state_labels = ("row", "col")

    def __init__(self, *, noise: float = 0.1, map: str = DEFAULT_MAP) -> None:
        super().__init__(noise=noise, map=map)
        self.grid = load_map(self.params["map"])
        self.grid.flags.writeable = False
        self.rows, self.cols = self.grid.shape
        start = np.argwhere(self.grid == START)[0]
        self.start = (int(start[0]), int(start[1]))
        self._noise = self.params["noise"]
        # nested lists: indexing them is much cheaper than indexing the array
        self._cells = [[int(v) for v in row] for row in self.grid]
        self._row, self._col = self.start

    def _initial_state(self) -> np.ndarray:
        self._row, self._col = self.start
        return np.array((float(self._row), float(self._col)))

    def _physics(self) -> dict:
        return {"row": self._row, "col": self._col}

    def _restore_physics(self, physics) -> np.ndarray:
        r, c = physics_field(physics, "row"), physics_field(physics, "col")
        if not (isinstance(r, int) and isinstance(c, int) and 0 <= r < self.rows
                and 0 <= c < self.cols) or self._cells[r][c] == WALL:
            raise ValueError(
                f"snapshot cell ({r!r}, {c!r}) is not a free cell of the "
                f"{self.rows}x{self.cols} map"
            )
        self._row, self._col = r, c
        return np.array((float(r), float(c)))

    def _transition(self, idx: list[int]):
        dr = idx[0] - 1
        dc = idx[1] - 1
        rng = self._rng
        # RLPy's order of draws: one uniform every step, then the random move if it fires
        if rng.random() < self._noise:
            k = int(rng.integers(9))
            dr = k // 3 - 1
            dc = k % 3 - 1
        r = self._row + dr
        c = self._col + dc
        if 0 <= r < self.rows and 0 <= c < self.cols and self._cells[r][c] != WALL:
            self._row, self._col = r, c
        cell = self._cells[self._row][self._col]
        if cell == GOAL:
            reward, terminal = GOAL_REWARD, True
        elif cell == PIT:
            reward, terminal = PIT_REWARD, True
        else:
            reward, terminal = STEP_REWARD, False
        half = reward / 2.0  # exact in binary floating point, so the halves sum to the reward
        state = np.array((float(self._row), float(self._col)))
        return state, np.array((half, half)), terminal, reward, ()
