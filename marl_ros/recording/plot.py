"""`marl-ros plot FILE --out DIR`: figures of a recorded run.

- `learning_curve.png`: the return of every finished episode against the learner's step count,
  from the learner's `episodes` topic (training returns, exploration included);
- `omega.png`: the last recorded Omega (`omega` topic) as a heatmap, sub-actions labelled;
- `omega_abs_sum.png`: the sum of |Omega| entries over learning (paper Fig. 3), from the
  learner's `learner_stats`;
- `positions.png` (helicopter runs): the positions visited, from the `pose` topic of every sim
  (paper Fig. 2): the horizontal plane, and the altitude over time.

Curves reuse `marl_ros.experiments.plots` (the experiment's figures); only the heatmap and the
positions are drawn here. A recording without any of these topics is refused with the list of
its topics.

The episodes and statistics are one run's (`run_choice`: `--run-id`, else the run the recorder
noted, else the only one in the file; a file of several runs and no note is refused); the
others' are left out and counted. Omega and the poses carry no run id: they are drawn from
every run in the file (a recording of one run, as `marl-ros launch` makes, has no others).
"""

from __future__ import annotations

import argparse
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from marl_ros.recording.commands import recording_command
from marl_ros.recording.mcap_io import Recording, RecordingError, RecordingPath, open_recording
from marl_ros.recording.run_choice import RunFilter, add_run_id_argument, choose, tally

if TYPE_CHECKING:
    import numpy as np

# numpy and the plots (numpy, matplotlib) are imported where they are used: the parser is built
# for `marl-ros --help` too, which should not load them.


@dataclass
class RunSeries:
    """What the figures need, decoded from a recording."""

    episodes: list[dict[str, float]] = field(default_factory=list)
    stats: list[dict[str, float]] = field(default_factory=list)
    omega: np.ndarray | None = None
    omega_names: tuple[str, ...] = ()
    positions: dict[str, np.ndarray] = field(default_factory=dict)  # namespace -> (T, 4): t,x,y,z
    domain: str = ""
    rejected: int = 0
    runs: RunFilter | None = None  # whose episodes and statistics these are
    other_runs: int = 0  # episodes and statistics of other runs, left out


def read_series(recording: Recording, run: int | str | None = None) -> RunSeries:
    """Decode the learner's outputs and the poses of a recording (malformed messages are
    counted in `rejected` and skipped), the episodes and statistics of one run (`run`, see
    the module docstring; RecordingError when several are found and none is chosen)."""
    import numpy as np
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message

    from marl_ros.ros import contract as ifc

    by_kind: dict[str, list[str]] = {}
    for topic in recording.topics:
        by_kind.setdefault(topic.rpartition("/")[2], []).append(topic)
    wanted = [t for k in (ifc.EPISODES, ifc.LEARNER_STATS, ifc.OMEGA, ifc.POSE, ifc.SIM_INFO)
              for t in by_kind.get(k, [])]
    series = RunSeries()
    if not [t for t in wanted if not t.endswith("/" + ifc.SIM_INFO)]:
        raise RecordingError(
            f"{recording.label} has nothing to plot: no {ifc.EPISODES}, {ifc.LEARNER_STATS}, "
            f"{ifc.OMEGA} or {ifc.POSE} topic (its topics: "
            f"{', '.join(sorted(recording.topics)) or 'none'})")
    poses: dict[str, list[tuple[float, float, float, float]]] = {}
    for msg in recording.messages(topics=wanted):
        kind = msg.topic.rpartition("/")[2]
        try:
            if kind == ifc.POSE:
                pose = deserialize_message(msg.data, PoseStamped).pose.position
                poses.setdefault(msg.topic.rpartition("/")[0] or "/", []).append(
                    (msg.log_time / 1e9, pose.x, pose.y, pose.z))
            elif kind == ifc.SIM_INFO:
                info = ifc.decode_sim_info(deserialize_message(msg.data, ifc.String))
                series.domain = series.domain or str(info["domain"])
            else:
                decoded = deserialize_message(msg.data, ifc.Float64MultiArray)
                if kind == ifc.EPISODES:
                    series.episodes.append(ifc.decode_episode(decoded))
                elif kind == ifc.LEARNER_STATS:
                    series.stats.append(ifc.decode_stats(decoded))
                else:
                    series.omega, series.omega_names = ifc.decode_omega(decoded)
        except (ifc.MalformedMessage, ValueError, TypeError):
            series.rejected += 1
    series.positions = {ns: np.array(p) for ns, p in poses.items()}
    _keep_one_run(recording, series, run)
    return series


def _keep_one_run(recording: Recording, series: RunSeries, run: int | str | None) -> None:
    """Keep the episodes and statistics of the chosen run (and statistics without a run id:
    a learner's before it serves one); count the others."""

    def found() -> Counter:
        import numpy as np

        counts: Counter = Counter()
        ids = np.array([row["run"] for row in series.episodes + series.stats], float)
        tally(counts, ids[~np.isnan(ids)])
        return counts

    series.runs = choose(recording.label, recording.run_ids, found, run,
                         "episodes and statistics")
    for name in ("episodes", "stats"):
        rows = getattr(series, name)
        kept = [row for row in rows if series.runs.keeps_one(row["run"], bound=True)]
        series.other_runs += len(rows) - len(kept)
        setattr(series, name, kept)


def _rows(series: RunSeries) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Curve rows in the `marl_ros.experiments.plots` format (one 'seed': the recorded run)."""
    import numpy as np

    base = {"domain": series.domain, "algo": "", "method": "recorded run", "seed": 0}
    curve = [dict(base, step=int(e["steps"]), eval_return=e["return"], eval_length=e["length"],
                  omega_abs_sum=float("nan")) for e in series.episodes]
    omega = [dict(base, step=int(s["steps"]), eval_return=float("nan"), eval_length=0.0,
                  omega_abs_sum=s["omega_abs_sum"]) for s in series.stats
             if np.isfinite(s["omega_abs_sum"])]
    return curve, omega


def omega_heatmap(omega: np.ndarray, names: tuple[str, ...], path: Path) -> Path:
    """Omega as a heatmap labelled with the sub-action names, saved to `path`."""
    import numpy as np

    from marl_ros.experiments.plots import pyplot, save_figure

    plt = pyplot()

    n = omega.shape[0]
    fig, ax = plt.subplots(figsize=(1.6 + 1.1 * n, 1.2 + 1.0 * n))
    image = ax.imshow(omega, cmap="viridis")
    ax.set_xticks(range(n), names, rotation=30, ha="right")
    ax.set_yticks(range(n), names)
    for i in range(n):
        for j in range(n):
            dark = omega[i, j] < (omega.min() + omega.max()) / 2  # viridis is dark at the bottom
            ax.text(j, i, f"{omega[i, j]:.3f}", ha="center", va="center",
                    color="white" if dark else "black", fontsize="small")
    fig.colorbar(image, ax=ax, shrink=0.8)
    ax.set_title(f"Omega (sum |Omega| = {np.abs(omega).sum():.3f})", fontsize="medium")
    return save_figure(fig, path)


def positions_figure(positions: dict[str, np.ndarray], path: Path) -> Path:
    """Positions visited (paper Fig. 2): the horizontal plane, and altitude step by step. The
    pose is in the world NED frame, so altitude is -z."""
    import numpy as np

    from marl_ros.experiments.plots import pyplot, save_figure

    plt = pyplot()

    fig, (plane, height) = plt.subplots(1, 2, figsize=(10.0, 4.2))
    for ns, p in sorted(positions.items()):
        k = np.arange(len(p))  # one pose per sim step: the step count, not wall time (lockstep)
        plane.scatter(p[:, 2], p[:, 1], c=k, s=3, cmap="viridis", label=ns)
        height.plot(k, -p[:, 3], linewidth=0.8, label=ns)
    plane.set_xlabel("east y (m)")
    plane.set_ylabel("north x (m)")
    plane.set_aspect("equal", adjustable="datalim")
    plane.set_title("positions visited (colour: step)", fontsize="medium")
    height.set_xlabel("sim step (pose messages)")
    height.set_ylabel("altitude -z (m)")
    height.set_title("altitude", fontsize="medium")
    for ax in (plane, height):
        ax.grid(True, alpha=0.3)
    if len(positions) > 1:
        height.legend(fontsize="small")
    return save_figure(fig, path)


def plot_recording(path: RecordingPath, out: str | os.PathLike[str],
                   run: int | str | None = None) -> list[Path]:
    """Write the figures a recording (a file, a folder, or a split recording's parts) allows
    into `out`, of run `run` (`read_series`); the files written."""
    return _plot(open_recording(path), out, run)[0]


def _plot(recording: Recording, out: str | os.PathLike[str],
          run: int | str | None) -> tuple[list[Path], RunSeries]:
    """`plot_recording`, and the series drawn."""
    from marl_ros.experiments.plots import curve_figure, omega_figure

    series = read_series(recording, run)
    name = recording.path.name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    curve, omega_rows = _rows(series)
    written = []
    if curve:
        written.append(curve_figure(curve, out / "learning_curve.png", ylabel="return of each "
                                    "training episode", title=f"{name}: episode "
                                    "returns"))
    if series.omega is not None:
        written.append(omega_heatmap(series.omega, series.omega_names, out / "omega.png"))
    if omega_rows:
        written.append(omega_figure(omega_rows, out / "omega_abs_sum.png",
                                    title=f"{name}: relationship"))
    if series.positions:
        written.append(positions_figure(series.positions, out / "positions.png"))
    if not written:
        raise RecordingError(f"{recording.label} has the learner's topics but no message on "
                             "them to plot")
    return written, series


def _run(args: argparse.Namespace) -> int:
    import sys

    written, series = _plot(open_recording(args.file), args.out, args.run_id)
    for path in written:
        print(path)
    if series.other_runs:
        print(f"plotted {series.runs.describe() if series.runs else 'every run'}; left out, as "
              f"other runs': {series.other_runs} episodes and statistics (Omega and the poses "
              "carry no run id: those of every run are drawn)", file=sys.stderr)
    return 0


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros plot`."""
    parser = recording_command(
        subparsers, "plot", "figures of a recorded run (learning curve, Omega, positions)",
        "Draw from a recording the learning curve, Omega as a heatmap, the sum of |Omega| over "
        "learning and, for the helicopter, the positions visited (paper Fig. 2).", _run)
    parser.add_argument("--out", required=True, help="directory for the figures (.png)")
    add_run_id_argument(parser, "episodes and statistics")
