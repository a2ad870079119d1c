"""`marl-ros launch`: the sims and the learner as separate processes over DDS, with live
progress.

    marl-ros launch --domain gridworld --steps 30000
    marl-ros launch --domain pst --sims 2 --mode realtime --rate-hz 50 --steps 2000
    marl-ros launch --domain helicopter --episodes 5 --record run.mcap --out runs/heli

Each sim runs `python -m marl_ros.ros.sim_node DOMAIN --ros-args ...` (namespace `/sim<k>` when
there
are several, seed `seed + k`), the learner `python -m marl_ros.ros.learner_node --ros-args ...`
serving them all, and with `--record` the MCAP recorder `python -m marl_ros.recording.recorder`
on every topic of the run. The recorder starts first (until it subscribes), then the learner
and the sims together: the sims hold their first observation until the learner and the recorder
listen, and the learner does not act until this process and the recorder listen to its topics
(`wait_for_subscribers`), so that nothing is missed. Their parameters go through
a generated ROS parameter file (`OUT/params.yaml`: the domain's defaults from
`marl_ros/configs/<domain>.yaml`, then `--set`); `--params-file` is passed after it, so its
values win. Progress (steps/s, the mean of the last 10 returns, sum |Omega|) comes from the
learner's `learner_stats` and `episodes` topics. At the end (the learner reached its step or
episode count) or on Ctrl-C everything is stopped with SIGINT (the learner writes its final
checkpoint, the recorder closes its file) and the outputs are listed.

The run happens in the current ROS graph (ROS_DOMAIN_ID), so `marl-ros topic echo` works on it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import IO, Any

from marl_ros.ros import procs

DOMAINS = ("gridworld", "pst", "helicopter")
STOP_TIMEOUT = 15.0
RECORDER_READY_TIMEOUT = 15.0


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "launch", help="run sims and the learner as ROS nodes (separate processes), with "
        "live progress", description=(__doc__ or "").split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(__doc__ or "").split("\n\n", 1)[1])
    p.add_argument("--domain", required=True, choices=DOMAINS)
    p.add_argument("--algo", default="gtd", help="gtd (default), gq, lspi or lstdq")
    p.add_argument("--method", default="mar", help="mar (default), independent or plain")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, help="learning steps in total (default: the "
                        "domain config's run length)")
    length.add_argument("--episodes", type=int, help="finished episodes in total")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rate-hz", type=float, default=10.0, help="sim steps per second in "
                   "realtime mode (default 10)")
    p.add_argument("--sims", type=int, default=1, help="number of sims (namespaces /sim0..)")
    p.add_argument("--seed", type=int, default=0, help="run seed (sim k gets seed + k)")
    p.add_argument("--record", metavar="FILE", help="record every topic of the run to MCAP")
    p.add_argument("--params-file", metavar="YAML", help="ROS parameter file for the nodes "
                   "(applied after the generated one)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="learner hyper-parameter (YAML value), repeatable")
    p.add_argument("--out", help="output directory (default runs/launch-DOMAIN-TIME)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=launch_command)


# ----- configuration -----------------------------------------------------------------------------


def _ros_value(value: Any, kind: type) -> Any:
    """A YAML value that the ROS parameter parser types as `kind` (floats keep a '.')."""
    if kind is float:
        return float(value)
    return value


def build_params(args: argparse.Namespace, out: Path) -> tuple[dict[str, Any], list[str]]:
    """The parameter file content (by fully qualified node name) and the sim namespaces."""
    from marl_ros.core.learners import ALGOS, METHODS, learner_params
    from marl_ros.errors import UserError
    from marl_ros.experiments.config import default_config, parse_sets, set_params
    from marl_ros.sims import DOMAINS as DOMAIN_CLASSES

    if args.algo not in ALGOS:
        raise UserError(f"--algo must be one of {', '.join(ALGOS)}, got {args.algo!r}")
    if args.method not in METHODS:
        raise UserError(f"--method must be one of {', '.join(METHODS)}, got {args.method!r}")
    if args.sims < 1:
        raise UserError(f"--sims must be >= 1, got {args.sims}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    for name in ("steps", "episodes"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise UserError(f"--{name} must be >= 1, got {value}")
    if not (0 < args.rate_hz <= 1000):
        raise UserError(f"--rate-hz must be in (0, 1000], got {args.rate_hz}")
    cfg = default_config(args.domain)
    kinds = {h.name: h.kind for h in learner_params(args.algo)}
    hyper = dict(cfg.get("learners", {}).get(args.algo, {}))
    hyper.update(parse_sets(args.set, set_params(args.algo)))
    hyper["method"] = args.method
    features = dict(cfg.get("features") or {})
    feature_name = features.pop("name", "auto")
    learner = {
        "algo": args.algo, "seed": args.seed, "mode": args.mode,
        "features": feature_name, "features_params": json.dumps(features),
        "checkpoint": str(out / "checkpoint.npz"),
        "checkpoint_every": 10000,
        "max_steps": 0 if args.steps is None and args.episodes else
        int(args.steps or cfg["run"]["steps"]),
        "max_episodes": int(args.episodes or 0),
    }
    for key, value in hyper.items():
        learner[key] = _ros_value(value, kinds.get(key, type(value)))
    namespaces = [""] if args.sims == 1 else [f"/sim{k}" for k in range(args.sims)]
    learner["sims"] = namespaces
    learner["wait_for_all_sims"] = len(namespaces) > 1
    # this process's monitor (and the recorder) must hear every episode
    learner["wait_for_subscribers"] = 2 if args.record else 1
    params: dict[str, Any] = {"/learner": {"ros__parameters": learner}}
    domain_kinds = {p.name: p.kind for p in DOMAIN_CLASSES[args.domain].PARAMETERS}
    for k, ns in enumerate(namespaces):
        sim = {"seed": args.seed + k, "mode": args.mode, "rate_hz": float(args.rate_hz),
               # the learner (and the recorder) must hear the first observation
               "wait_for_subscribers": 2 if args.record else 1}
        for key, value in (cfg.get("domain_params") or {}).items():
            sim[key] = _ros_value(value, domain_kinds.get(key, type(value)))
        params[f"{ns}/{args.domain}_sim"] = {"ros__parameters": sim}
    return params, namespaces


def run_topics(domain: str, namespaces: list[str]) -> list[str]:
    """Every topic of a run (for the recorder), resolved."""
    from marl_ros.ros import contract as ifc

    names = []
    for spec in ifc.TOPICS:
        if spec.publisher == "sim" or (spec.publisher == "helicopter sim"
                                       and domain == "helicopter"):
            names += [ifc.namespaced(ns or "/", spec.name) for ns in namespaces]
        elif spec.publisher == "learner":
            names.append("/" + spec.name)
    return names


# ----- the run -----------------------------------------------------------------------------------


class _Monitor:
    """Subscribes to the learner's statistics and episodes (in its own rclpy context)."""

    def __init__(self, episodes_csv: Path) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        from marl_ros.ros import contract as ifc

        self.rclpy, self.ifc = rclpy, ifc
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("_marl_ros_launch", context=self.context,
                         start_parameter_services=False)
        self.stats: dict[str, float] = {}
        self.returns: deque[float] = deque(maxlen=10)
        self.n_episodes = 0
        self._csv_file: IO[str] = episodes_csv.open("w", newline="")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(ifc.EPISODE_FIELDS)
        self.node.create_subscription(ifc.Float64MultiArray, ifc.LEARNER_STATS, self._on_stats,
                                      ifc.STREAM_QOS)
        self.node.create_subscription(ifc.Float64MultiArray, ifc.EPISODES, self._on_episode,
                                      ifc.HISTORY_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_stats(self, msg: Any) -> None:
        try:
            self.stats = self.ifc.decode_stats(msg)
        except self.ifc.MalformedMessage:
            pass

    def _on_episode(self, msg: Any) -> None:
        try:
            ep = self.ifc.decode_episode(msg)
        except self.ifc.MalformedMessage:
            return
        self.n_episodes += 1
        self.returns.append(ep["return"])
        self._csv.writerow([repr(ep[k]) if k == "return" else int(ep[k])
                            for k in self.ifc.EPISODE_FIELDS])

    def subscribers(self, topic: str) -> int:
        return self.node.count_subscribers(topic)

    def spin(self, seconds: float) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def close(self) -> None:
        self._csv_file.close()
        self.node.destroy_node()
        self.executor.shutdown()
        self.rclpy.try_shutdown(context=self.context)


def _fmt(x: float | None, spec: str = ".4g") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def launch_command(args: argparse.Namespace) -> int:
    import yaml

    from marl_ros.errors import UserError

    out = Path(args.out or f"runs/launch-{args.domain}-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.params_file and not Path(args.params_file).is_file():
        raise UserError(f"--params-file {args.params_file!r} is not a file")
    record = Path(args.record) if args.record else None
    if record is not None and record.exists():
        raise UserError(f"--record {str(record)!r} exists; choose a new file")
    try:
        params, namespaces = build_params(args, out)
    except ValueError as err:
        raise UserError(str(err)) from None
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    params_path = out / "params.yaml"
    params_path.write_text(yaml.safe_dump(params, sort_keys=False))
    param_args = ["--params-file", str(params_path)]
    if args.params_file:
        param_args += ["--params-file", args.params_file]

    children: dict[str, subprocess.Popen[str]] = {}
    log_files: list[IO[str]] = []

    def start(name: str, cmd: list[str]) -> subprocess.Popen[str]:
        handle = (logs / f"{name}.log").open("w")
        log_files.append(handle)
        proc = procs.spawn(cmd, stdout=handle, stderr=subprocess.STDOUT)
        children[name] = proc
        return proc

    monitor = _Monitor(out / "episodes.csv")
    total = args.episodes or params["/learner"]["ros__parameters"]["max_steps"]
    unit = "episode" if args.episodes else "step"
    bar = None
    status = "finished"
    started = time.monotonic()
    try:
        if record is not None:
            topics = run_topics(args.domain, namespaces)
            start("recorder", procs.python_cmd("marl_ros.recording.recorder", "-o", str(record),
                                               "--topics", *topics))
            first = topics[0]
            try:
                procs.wait_for(lambda: _spin_check(monitor, lambda: monitor.subscribers(first)),
                               RECORDER_READY_TIMEOUT, f"the recorder to subscribe to {first}")
            except TimeoutError as err:
                raise UserError(f"{err}; see {logs / 'recorder.log'}") from None
        # The sims hold their first observation until the learner (and the recorder) listen,
        # the learner holds until this process (and the recorder) listen to its episodes.
        learner = start("learner", procs.python_cmd("marl_ros.ros.learner_node", "--ros-args",
                                                    *param_args))
        for k, ns in enumerate(namespaces):
            remap = ["-r", f"__ns:={ns}"] if ns else []
            start(f"sim{k}" if ns else "sim", procs.python_cmd(
                "marl_ros.ros.sim_node", args.domain, "--ros-args", *remap, *param_args))
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=total, unit=unit, desc=f"{args.domain} {args.algo}/{args.method}",
                       dynamic_ncols=True)
        while learner.poll() is None:
            monitor.spin(0.1)
            dead = [n for n, p in children.items() if n != "learner" and p.poll() is not None]
            if dead:
                status = f"{', '.join(dead)} exited early"
                break
            if bar is not None:
                done = monitor.n_episodes if args.episodes else int(monitor.stats.get("steps", 0))
                bar.update(max(0, min(total, done) - bar.n))
                s = monitor.stats
                bar.set_postfix_str(
                    f"{_fmt(s.get('steps_per_second'), '.0f')} steps/s, return(10) "
                    f"{_fmt(_mean(monitor.returns))}, sum|Omega| "
                    f"{_fmt(s.get('omega_abs_sum'))}", refresh=False)
        if learner.poll() is not None and learner.returncode != 0:
            status = f"the learner exited with status {learner.returncode}"
    except KeyboardInterrupt:
        status = "interrupted"
    finally:
        if bar is not None:
            bar.close()
        # The learner first (final checkpoint), then the sims, the recorder last.
        order = ["learner"] + [n for n in children if n not in ("learner", "recorder")]
        codes = {}
        for name in order + (["recorder"] if "recorder" in children else []):
            if name in children:
                codes[name] = procs.stop(children[name], signal.SIGINT, STOP_TIMEOUT)
        for _ in range(5):  # late statistics and episodes
            monitor.spin(0.05)
        final = dict(monitor.stats)
        returns = list(monitor.returns)
        n_episodes = monitor.n_episodes
        monitor.close()
        for handle in log_files:
            handle.close()
    summary = {
        "command": ["marl-ros", *sys.argv[1:]], "status": status, "domain": args.domain,
        "algo": args.algo, "method": args.method, "mode": args.mode, "sims": namespaces,
        "seed": args.seed, "wall_time_s": time.monotonic() - started,
        "final_stats": final, "episodes_seen": n_episodes, "last_returns": returns,
        "exit_codes": codes,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{status}: {_fmt(final.get('steps'), '.0f')} steps, "
          f"{_fmt(final.get('episodes'), '.0f')} episodes, mean of the last returns "
          f"{_fmt(_mean(returns))}, sum|Omega| {_fmt(final.get('omega_abs_sum'))}")
    first, last = _episode_means(out / "episodes.csv")
    if first is not None:
        print(f"learning: the first {first[2]} episodes: mean return {first[0]:.4g}, mean "
              f"length {first[1]:.4g} steps; the last {last[2]}: {last[0]:.4g}, "
              f"{last[1]:.4g} steps")
    print(f"outputs in {out}/:")
    for path in (out / "checkpoint.npz", out / "episodes.csv", out / "summary.json",
                 params_path, logs):
        if path.exists():
            print(f"  {path}")
    if record is not None:
        print(f"  recording: {record}")
    if status == "interrupted":
        return 130
    return 0 if status == "finished" and all(c == 0 for c in codes.values()) else 1


def _episode_means(path: Path) -> tuple[Any, Any]:
    """(mean return, mean length, count) of the first and of the last tenth (at least 1, at
    most 10) of the episodes in episodes.csv; (None, None) without episodes."""
    try:
        with path.open() as handle:
            rows = [(float(r["return"]), float(r["length"])) for r in csv.DictReader(handle)]
    except (OSError, KeyError, ValueError):
        return None, None
    if not rows:
        return None, None
    k = max(1, min(10, len(rows) // 10))

    def mean(part: list[tuple[float, float]]) -> tuple[float, float, int]:
        return (sum(r for r, _ in part) / k, sum(n for _, n in part) / k, k)

    return mean(rows[:k]), mean(rows[-k:])


def _spin_check(monitor: _Monitor, condition: Any) -> Any:
    monitor.spin(0.02)
    return condition()


def _mean(values: Any) -> float | None:
    values = list(values)
    return sum(values) / len(values) if values else None
