"""`marl-ros launch`: the sims and the learner as separate processes over DDS, with live
progress.

    marl-ros launch --domain gridworld --steps 30000
    marl-ros launch --domain pst --sims 2 --mode realtime --rate-hz 50 --steps 2000
    marl-ros launch --domain helicopter --episodes 5 --record run.mcap --out runs/heli
    marl-ros launch --domain gridworld --steps 200000 --record run.mcap --respawn

Each sim runs `python -m marl_ros.ros.sim_node DOMAIN --ros-args ...` (namespace `/sim<k>` when
there are several, seed `seed + k`), the learner `python -m marl_ros.ros.learner_node
--ros-args ...` serving them all, and with `--record` the MCAP recorder `python -m
marl_ros.recording.recorder` on every topic of the run. The recorder starts first (until it
subscribes), then the learner and the sims together: the sims hold their first observation
until the learner and the recorder listen, and the learner does not act until this process and
the recorder listen to its topics (`wait_for_subscribers`), so that nothing is missed. Their
parameters go through a generated ROS parameter file (`OUT/params.yaml`: the domain's defaults
from `marl_ros/configs/<domain>.yaml`, then `--set`); `--params-file` is passed after it, so its
values win. Every parameter of every node is checked here before any node starts: rcl reads
the parameter files as the nodes will, and each node's parameters are declared with the specs
the nodes declare (so a bad value is one line naming the node and the parameter, at once).
Progress (steps/s, the mean of the last 10 returns, sum |Omega|) comes from the learner's
`learner_stats` and `episodes` topics.

At the end (the learner reached its step or episode count), on Ctrl-C, SIGTERM or SIGHUP
everything is stopped with SIGINT, the learner first (it writes its final checkpoint), the
recorder last (it closes its file), then the summary is written (`OUT/summary.json`) and the
outputs are listed.

Dying children: without `--respawn`, a sim or the learner that dies ends the run (the rest is
stopped as above). The recorder is an observer: when it dies, learning goes on, its file is
repaired at the end (`marl-ros inspect --repair`) and the summary says where the recording
stopped; a recorder that fell behind and lost messages on the way (it says which, and is told
to exit 3 then) makes the recording incomplete, and the summary says so. With `--respawn [N]`
a dead child is restarted, up to N times each (default 3): a sim with its parameters (a new
session: the learner joins it), the learner from its last checkpoint (`resume_from`; from
scratch before the first one), the recorder into the next part of a split recording
(`run.mcap`, then `run_1.mcap`, `run_2.mcap`, ... as rosbag2 splits; `inspect`, `plot`,
`replay` and `learn-offline` take the parts in order, or their folder). The summary lists
every restart.

Restarting the recorder only with `--respawn` (not always) keeps one rule for every child: a
run never starts processes or writes files that were not asked for, and a recorder that died of
a full disk would only die again.

The run happens in the current ROS graph (ROS_DOMAIN_ID), under `--namespace` if given, so
`marl-ros topic echo` works on it. Run identity: every run gets a random run id, given to every
node (`run_id`); the learner acts only on its run's observations, the sims take only its
commands, the recorder notes it in the recording, and this process's monitor writes to
episodes.csv and the summary only the episodes and statistics of its run's learner. Before
anything starts, a graph that another service uses (another launch of this machine on the
same domain and namespace, or anything heard on the run's topics) is refused, naming
ROS_DOMAIN_ID and the ways out (another domain id, or `--namespace`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import IO, Any

from marl_ros.ros import procs
from marl_ros.ros.procs import EXIT_LOST
from marl_ros.ros.supervisor import StopSignals, Supervisor

DOMAINS = ("gridworld", "pst", "helicopter")
STOP_TIMEOUT = 15.0
RECORDER_READY_TIMEOUT = 15.0
DEFAULT_RESPAWN = 3
SPLIT_PARTS_CHECKED = 100  # --record X.mcap with --respawn: X_1.mcap .. must not exist
SPIN_BATCH = 1000  # the most messages one spin of the monitor takes (the watch loop goes on)


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros launch`."""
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
    p.add_argument("--namespace", default="", metavar="NS", help="run every node under this "
                   "ROS namespace (e.g. /run2: a second run on the same ROS_DOMAIN_ID)")
    p.add_argument("--record", metavar="FILE", help="record every topic of the run to MCAP")
    p.add_argument("--params-file", metavar="YAML", help="ROS parameter file for the nodes "
                   "(applied after the generated one)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="learner hyper-parameter (YAML value), repeatable")
    p.add_argument("--out", help="output directory (default runs/launch-DOMAIN-TIME)")
    p.add_argument("--respawn", nargs="?", type=int, const=DEFAULT_RESPAWN, default=0,
                   metavar="N", help="restart a sim, the learner (from its last checkpoint) or "
                   f"the recorder (into the next split file) that dies, up to N times each "
                   f"(default {DEFAULT_RESPAWN})")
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
    prefix = checked_namespace(args.namespace)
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
        "run_id": args.run_id,
    }
    for key, value in hyper.items():
        learner[key] = _ros_value(value, kinds.get(key, type(value)))
    namespaces = [""] if args.sims == 1 else [f"{prefix}/sim{k}" for k in range(args.sims)]
    learner["sims"] = namespaces
    learner["wait_for_all_sims"] = len(namespaces) > 1
    # this process's monitor (and the recorder) must hear every episode
    learner["wait_for_subscribers"] = 2 if args.record else 1
    params: dict[str, Any] = {f"{prefix}/learner": {"ros__parameters": learner}}
    domain_kinds = {p.name: p.kind for p in DOMAIN_CLASSES[args.domain].PARAMETERS}
    for k, ns in enumerate(namespaces):
        sim = {"seed": args.seed + k, "mode": args.mode, "rate_hz": float(args.rate_hz),
               # the learner (and the recorder) must hear the first observation
               "wait_for_subscribers": 2 if args.record else 1, "run_id": args.run_id}
        for key, value in (cfg.get("domain_params") or {}).items():
            sim[key] = _ros_value(value, domain_kinds.get(key, type(value)))
        params[f"{ns or prefix}/{args.domain}_sim"] = {"ros__parameters": sim}
    return params, namespaces


def checked_namespace(namespace: str) -> str:
    """`--namespace` as a prefix ('' for none, else '/a/b' without a trailing '/');
    UserError unless it is a valid ROS namespace."""
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    from marl_ros.errors import UserError

    prefix = namespace.strip().rstrip("/")
    if not prefix:
        return ""
    try:
        validate_namespace(prefix)
    except InvalidNamespaceException as err:
        problem = " ".join(str(err).split()).split(": ", 1)[-1]
        raise UserError(f"--namespace {namespace!r} is not a ROS namespace ({problem}); "
                        "e.g. /run2") from None
    return prefix


def run_topics(domain: str, namespaces: list[str], prefix: str = "") -> list[str]:
    """Every topic of a run (for the recorder), resolved (the run under `prefix`, e.g.
    '/run2', or '')."""
    from marl_ros.ros import contract as ifc

    names = []
    for spec in ifc.TOPICS:
        if spec.publisher == "sim" or (spec.publisher == "helicopter sim"
                                       and domain == "helicopter"):
            names += [ifc.namespaced(ns or prefix or "/", spec.name) for ns in namespaces]
        elif spec.publisher == "learner":
            names.append(ifc.namespaced(prefix or "/", spec.name))
    return names


# ----- the run -----------------------------------------------------------------------------------


class _Monitor:
    """Subscribes to the learner's statistics and episodes (in this process's own rclpy
    context, in the run's namespace), writes OUT/episodes.csv. It takes only those of its run
    (`run_id`); the others, and anything malformed, are counted in `rejections`."""

    def __init__(self, episodes_csv: Path, context: Any, run_id: int, prefix: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from marl_ros.ros import contract as ifc
        from marl_ros.ros.topics import HISTORY_READER_QOS

        self.rclpy, self.ifc = rclpy, ifc
        self.context = context  # this process's default context (`checked_context`)
        self.run_id = run_id
        self.node = Node("_marl_ros_launch", namespace=prefix or "/", context=self.context,
                         start_parameter_services=False)
        self.stats: dict[str, float] = {}
        self.returns: deque[float] = deque(maxlen=10)
        self.n_episodes = 0
        self.taken = 0  # messages handled, of this run or not
        self.rejections = ifc.Rejections()
        self._csv_file: IO[str] = episodes_csv.open("w", newline="")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(ifc.EPISODE_FIELDS)
        # raw: whatever comes is decoded (and refused if it must be) here, never in rclpy
        self.node.create_subscription(ifc.Float64MultiArray, ifc.LEARNER_STATS, self._on_stats,
                                      ifc.STREAM_QOS, raw=True)
        self.node.create_subscription(ifc.Float64MultiArray, ifc.EPISODES, self._on_episode,
                                      HISTORY_READER_QOS, raw=True)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _of_this_run(self, raw: bytes, decode: Any) -> dict[str, float] | None:
        """The decoded message if it is of this run; else None (counted by kind)."""
        self.taken += 1
        try:
            values = decode(raw)
        except self.ifc.MalformedMessage as err:
            self.rejections.add(err.kind)
            return None
        if values["run"] != self.run_id:
            self.rejections.add("run")
            return None
        return values

    def _on_stats(self, raw: bytes) -> None:
        stats = self._of_this_run(raw, self.ifc.decode_stats)
        if stats is not None:
            self.stats = stats

    def _on_episode(self, raw: bytes) -> None:
        ep = self._of_this_run(raw, self.ifc.decode_episode)
        if ep is None:
            return
        self.n_episodes += 1
        self.returns.append(ep["return"])
        self._csv.writerow([repr(ep[k]) if k == "return" else int(ep[k])
                            for k in self.ifc.EPISODE_FIELDS])

    def subscribers(self, topic: str) -> int:
        """Subscriptions to `topic` (the recorder's, while it starts)."""
        return self.node.count_subscribers(topic)

    def spin(self, seconds: float) -> None:
        """Take the messages that came, waiting up to `seconds` for the first: all that are
        waiting (up to SPIN_BATCH), not one per call, so that a monitor that fell behind (a
        loaded machine, a flood of foreign messages) catches up instead of losing the run's
        last episodes at the stop."""
        taken = self.taken
        self.executor.spin_once(timeout_sec=seconds)
        for _ in range(SPIN_BATCH):
            if self.taken == taken:
                return
            taken = self.taken
            self.executor.spin_once(timeout_sec=0.0)

    def drain(self, quiet: float, deadline: float) -> None:
        """Take messages until none came for `quiet` seconds, or `deadline` seconds passed:
        the late statistics and episodes once the learner stopped."""
        end = time.monotonic() + deadline
        while time.monotonic() < end:
            taken = self.taken
            self.spin(quiet)
            if self.taken == taken:
                return

    def close(self) -> None:
        """Close episodes.csv, the node and the context."""
        self._csv_file.close()
        self.node.destroy_node()
        self.executor.shutdown()
        self.rclpy.try_shutdown()  # the default context (`checked_context`)


def _fmt(x: float | None, spec: str = ".4g") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def split_part(path: Path, index: int) -> Path:
    """Part `index` of the split recording `path` (0: `path` itself): `run.mcap`, `run_1.mcap`,
    `run_2.mcap`, ... (`marl_ros.recording.mcap_io.split_part_key` sorts them)."""
    return path if index == 0 else path.with_name(f"{path.stem}_{index}{path.suffix}")


def checked_paths(args: argparse.Namespace) -> tuple[Path, Path | None]:
    """The output folder and the recording file; UserError naming the option and the path
    unless they can be written (checked before anything starts)."""
    from marl_ros.errors import UserError

    out = Path(args.out or f"runs/launch-{args.domain}-{time.strftime('%Y%m%d-%H%M%S')}")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {str(out)!r} is a file; give a folder (new or existing)")
    if args.params_file and not Path(args.params_file).is_file():
        raise UserError(f"--params-file {args.params_file!r} is not a file")
    if args.respawn < 0:
        raise UserError(f"--respawn must be >= 0, got {args.respawn}")
    record = Path(args.record) if args.record else None
    if record is None:
        return out, None
    if record.exists():
        raise UserError(f"--record {str(record)!r} exists; choose a new file")
    folder = record.parent
    if folder.resolve() == out.resolve() and not folder.is_dir():
        # the run makes its --out folder: recording into it is fine if it can be made
        folder = next(p for p in folder.resolve().parents if p.is_dir())
    elif not folder.is_dir():
        raise UserError(f"--record {str(record)!r}: the folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"--record {str(record)!r}: the folder {str(folder)!r} is not writable")
    if args.respawn:
        taken = [p for p in (split_part(record, k) for k in range(1, SPLIT_PARTS_CHECKED))
                 if p.exists()]
        if taken:
            raise UserError(f"--record {str(record)!r} with --respawn: {str(taken[0])!r} "
                            "exists (a part of an earlier split recording?); choose a new name")
    return out, record


def checked_context(args: argparse.Namespace, params: dict[str, Any],
                    namespaces: list[str]) -> Any:
    """This process's default ROS context, initialized with the parameter files the nodes get
    (rcl reads them here as it will there), after every node's parameters were declared in it
    with the specs the nodes declare; UserError (one line naming the node and the parameter)
    otherwise."""
    import tempfile

    import rclpy
    import yaml

    from marl_ros.errors import UserError
    from marl_ros.ros.node_common import RosArgumentError, init_ros

    with tempfile.TemporaryDirectory() as tmp:  # nothing is written to --out before the checks
        generated = Path(tmp) / "params.yaml"
        generated.write_text(yaml.safe_dump(params, sort_keys=False))
        files = ["--params-file", str(generated)]
        if args.params_file:
            files += ["--params-file", args.params_file]
        try:  # this process's default context (what rcl says about a bad file: one line)
            init_ros(["marl-ros launch", "--ros-args", *files])
        except RosArgumentError as err:
            raise UserError(str(err).replace(str(generated), "(generated)")) from None
    context = rclpy.get_default_context()
    try:
        _declare_every_parameter(context, args.domain, namespaces,
                                 checked_namespace(args.namespace))
    except BaseException:
        rclpy.try_shutdown()  # the default context (a later init in this process gets a new one)
        raise
    return context


def claim_graph(args: argparse.Namespace, context: Any, namespaces: list[str]) -> Any:
    """The run's lock on its graph (`identity.LaunchLock`: ROS_DOMAIN_ID and namespace), after
    checking that no other service uses the run's topics (`identity.another_service`);
    UserError naming ROS_DOMAIN_ID and the ways out otherwise (the context is shut down)."""
    import rclpy

    from marl_ros.errors import UserError
    from marl_ros.ros.identity import LaunchLock, another_service

    prefix = checked_namespace(args.namespace)
    domain_id = os.environ.get("ROS_DOMAIN_ID") or "0"
    lock = LaunchLock(domain_id, prefix or "/")
    found = (f"another marl-ros launch ({lock.holder}) runs there" if not lock.held else
             another_service(context, run_topics(args.domain, namespaces, prefix)))
    if not found:
        return lock
    lock.release()
    rclpy.try_shutdown()  # the default context (`checked_context`)
    other = (int(domain_id) + 1) % 233 if domain_id.isdigit() else 1
    raise UserError(f"another service uses this ROS graph (ROS_DOMAIN_ID={domain_id}, "
                    f"namespace {prefix or '/'}): {found}; start this run on another domain "
                    f"(e.g. ROS_DOMAIN_ID={other} marl-ros launch ...) or in its own namespace "
                    "(--namespace /run2)")


def _declare_every_parameter(context: Any, domain: str, namespaces: list[str],
                             prefix: str) -> None:
    """Declare, on a stand-in of each node of the run (same name and namespace, so the same
    parameters reach it), every parameter the node declares; UserError on the first refusal
    (also for a `resume_from` checkpoint that cannot drive the run's sims)."""
    from rclpy.node import Node

    from marl_ros.core.learners import learner_params
    from marl_ros.errors import UserError
    from marl_ros.ros.learner_node import LEARNER_PARAMS
    from marl_ros.ros.node_common import ParameterError, declare
    from marl_ros.ros.sim_node import SIM_PARAMS
    from marl_ros.sims import DOMAINS, make_domain

    learner_values: dict[str, Any] = {}
    envs: list[Any] = []

    def learner(node: Any) -> None:
        learner_values.update(declare(node, LEARNER_PARAMS))
        learner_values.update(declare(node, learner_params(learner_values["algo"])))

    def sim(node: Any) -> None:
        domain_params = declare(node, DOMAINS[domain].PARAMETERS)
        declare(node, SIM_PARAMS)
        envs.append(make_domain(domain, **domain_params))

    nodes = [("learner", prefix or "/", learner)] + [
        (f"{domain}_sim", ns or prefix or "/", sim) for ns in namespaces]
    for name, namespace, check in nodes:
        node = Node(name, namespace=namespace, context=context, start_parameter_services=False,
                    enable_rosout=False)
        try:
            check(node)
        except (ParameterError, ValueError) as err:
            raise UserError(f"node {node.get_fully_qualified_name()}: {err}") from None
        finally:
            node.destroy_node()
    if learner_values["resume_from"]:
        _check_resume(learner_values, envs[0], f"{prefix}/learner")


def _check_resume(learner: dict[str, Any], env: Any, node: str) -> None:
    """UserError unless the learner's `resume_from` checkpoint is one of its algo and method
    and fits the sims of the run (`identity.resume_misfit`: both shapes named)."""
    from marl_ros.core.agent import Agent
    from marl_ros.errors import UserError
    from marl_ros.ros.identity import resume_misfit

    path = learner["resume_from"]
    try:
        agent = Agent.load(path)
    except ValueError as err:
        raise UserError(f"node {node}: parameter 'resume_from': {err}") from None
    cfg = agent.learner.config()
    if (cfg["algo"], cfg["method"]) != (learner["algo"], learner["method"]):
        raise UserError(f"node {node}: parameter 'resume_from': {path} is a checkpoint of "
                        f"{cfg['algo']}/{cfg['method']}, this run learns "
                        f"{learner['algo']}/{learner['method']}")
    misfit = resume_misfit(agent, len(env.state_labels), tuple(env.sub_action_sizes), env.name)
    if misfit is not None:
        raise UserError(f"node {node}: parameter 'resume_from': {path} cannot drive this run's "
                        f"sims: {misfit}")


class _Run:
    """One launch run: its children (`Supervisor`), the monitor, and what became of them."""

    def __init__(self, args: argparse.Namespace, out: Path, params: dict[str, Any],
                 namespaces: list[str], record: Path | None, context: Any,
                 signals: StopSignals) -> None:
        self.args, self.out, self.namespaces, self.record = args, out, namespaces, record
        self.params_path = out / "params.yaml"
        self.param_args = ["--params-file", str(self.params_path)]
        if args.params_file:
            self.param_args += ["--params-file", args.params_file]
        self.prefix = checked_namespace(args.namespace)
        self.started = time.monotonic()
        self.supervisor = Supervisor(out / "logs", args.respawn, self.started)
        self.signals = signals
        self.monitor = _Monitor(out / "episodes.csv", context, args.run_id, self.prefix)
        self.total = args.episodes or \
            params[f"{self.prefix}/learner"]["ros__parameters"]["max_steps"]
        self.parts: list[Path] = []  # the recording, part after part
        self.part_codes: dict[Path, int] = {}  # how the recorder of each part ended
        self.recording_stopped = ""  # why the recording ended before the run

    # ----- commands ----------------------------------------------------------------------------

    def observers(self) -> int:
        """Who must hear the first messages of a (re)started node: this monitor, and the
        recorder while it runs."""
        return 1 + (self.record is not None and self.supervisor.exited("recorder") is None)

    def learner_cmd(self, resume: Path | None = None, restart: bool = False) -> list[str]:
        """The learner's command line (a restart: from `resume`, the last checkpoint, if any;
        -p after the parameter files wins over them)."""
        extra = ["-p", f"wait_for_subscribers:={self.observers()}"] if restart else []
        if resume is not None:
            extra += ["-p", f"resume_from:={resume}"]
        remap = ["-r", f"__ns:={self.prefix}"] if self.prefix else []
        return procs.python_cmd("marl_ros.ros.learner_node", "--ros-args", *remap,
                                *self.param_args, *extra)

    def sim_cmd(self, namespace: str, restart: bool = False) -> list[str]:
        """The command line of the sim in `namespace`."""
        where = namespace or self.prefix
        remap = ["-r", f"__ns:={where}"] if where else []
        extra = ["-p", f"wait_for_subscribers:={self.observers()}"] if restart else []
        return procs.python_cmd("marl_ros.ros.sim_node", self.args.domain, "--ros-args",
                                *remap, *self.param_args, *extra)

    def recorder_cmd(self) -> list[str]:
        """The recorder's command line, into the next part of the recording."""
        assert self.record is not None
        part = split_part(self.record, len(self.parts))
        self.parts.append(part)
        return procs.python_cmd("marl_ros.recording.recorder", "-o", str(part), "--topics",
                                *self.topics(), "--ros-args", "-p", f"run_id:={self.args.run_id}",
                                "-p", f"lost_exit_status:={EXIT_LOST}")

    def topics(self) -> list[str]:
        """Every topic of the run, resolved."""
        return run_topics(self.args.domain, self.namespaces, self.prefix)

    # ----- the run -------------------------------------------------------------------------------

    def start(self) -> None:
        """The recorder (until it subscribes), then the learner and the sims together."""
        from marl_ros.errors import UserError

        if self.record is not None:
            self.supervisor.start("recorder", self.recorder_cmd())
            first = self.topics()[0]
            try:
                procs.wait_for(lambda: self.signals.received or _spin_check(
                    self.monitor, lambda: self.monitor.subscribers(first)),
                    RECORDER_READY_TIMEOUT, f"the recorder to subscribe to {first}")
            except TimeoutError as err:
                raise UserError(f"{err}; see {self.out / 'logs' / 'recorder.log'}") from None
            if self.signals.received:
                return
        # The sims hold their first observation until the learner (and the recorder) listen,
        # the learner holds until this process (and the recorder) listen to its episodes.
        self.supervisor.start("learner", self.learner_cmd())
        for k, ns in enumerate(self.namespaces):
            self.supervisor.start(self.sim_name(k), self.sim_cmd(ns))

    def sim_name(self, k: int) -> str:
        """Sim k's name in the logs and the summary."""
        return f"sim{k}" if self.namespaces[k] else "sim"

    def watch(self) -> str:
        """Follow the run until it ends; its status ('finished', 'interrupted by SIGTERM',
        what died)."""
        bar = None
        if not self.args.quiet:
            from tqdm import tqdm

            a = self.args
            bar = tqdm(total=self.total, unit="episode" if a.episodes else "step",
                       desc=f"{a.domain} {a.algo}/{a.method}", dynamic_ncols=True)
        try:
            while True:
                self.monitor.spin(0.1)
                if self.signals.received is not None:
                    return f"interrupted by {self.signals.name}"
                ended = self.check_children()
                if ended:
                    return ended
                if bar is not None:
                    try:
                        self.show(bar)
                    except OSError:  # the terminal went away (SIGHUP): no more bar
                        bar = None
        finally:
            if bar is not None:
                with contextlib.suppress(OSError):
                    bar.close()

    def check_children(self) -> str:
        """Restart or report the children that died; the run's status if it is over, else ''."""
        code = self.supervisor.exited("learner")
        if code == 0:
            return "finished"
        if code is not None:
            checkpoint = self.out / "checkpoint.npz"
            resume = checkpoint if checkpoint.is_file() else None
            detail = f"resumed from {resume}" if resume else "from scratch (no checkpoint yet)"
            if not self.supervisor.restart("learner", self.learner_cmd(resume, restart=True),
                                           detail):
                return f"the learner exited with status {code}{self.gave_up('learner')}"
        for k, ns in enumerate(self.namespaces):
            name = self.sim_name(k)
            code = self.supervisor.exited(name)
            if code is not None and not self.supervisor.restart(
                    name, self.sim_cmd(ns, restart=True), "a new session; the learner joins it"):
                return f"{name} exited early (status {code}){self.gave_up(name)}"
        code = self.supervisor.exited("recorder") if not self.recording_stopped else None
        if code is not None:
            self.part_codes[self.parts[-1]] = code
            at = time.monotonic() - self.started
            part = split_part(self.record, len(self.parts)) if self.record else None
            if not self.supervisor.restart("recorder", self.recorder_cmd(), f"into {part}"):
                self.parts.pop()  # the part it would have written
                self.recording_stopped = (
                    f"the recorder exited with status {code} at {at:.1f} s"
                    f"{self.gave_up('recorder') or ' (--respawn restarts it into the next part)'}"
                    "; learning went on without recording")
        return ""

    def gave_up(self, name: str) -> str:
        """' (restarted N times)' once `name` used up its restarts ('' without --respawn)."""
        restarts = self.supervisor.children[name].restarts
        return f" (restarted {restarts} times)" if self.args.respawn else ""

    def show(self, bar: Any) -> None:
        """The progress bar: steps or episodes, steps/s, return(10), sum|Omega|."""
        m = self.monitor
        done = m.n_episodes if self.args.episodes else int(m.stats.get("steps", 0))
        bar.update(max(0, min(self.total, done) - bar.n))
        s = m.stats
        bar.set_postfix_str(f"{_fmt(s.get('steps_per_second'), '.0f')} steps/s, return(10) "
                            f"{_fmt(_mean(m.returns))}, sum|Omega| "
                            f"{_fmt(s.get('omega_abs_sum'))}", refresh=False)

    def stop(self) -> dict[str, int]:
        """Stop every child: the learner first (its final checkpoint), the recorder last (it
        closes its file); then the late statistics and episodes. Exit statuses by child."""
        names = list(self.supervisor.children)
        order = [n for n in ("learner", *names) if n in names and n != "recorder"]
        order = list(dict.fromkeys(order)) + (["recorder"] if "recorder" in names else [])
        codes = self.supervisor.stop(order, STOP_TIMEOUT, self.signals)
        if self.parts and self.parts[-1] not in self.part_codes:
            self.part_codes[self.parts[-1]] = codes.get("recorder", 0)
        self.monitor.drain(quiet=0.2, deadline=10.0)  # late statistics and episodes
        return codes

    def repair_parts(self) -> list[str]:
        """Complete the parts whose recorder died (`marl-ros inspect --repair`, in a child:
        the recording room is not imported here); one line per part."""
        lines = []
        for part, code in self.part_codes.items():
            if code in (0, EXIT_LOST) or not part.exists():  # complete files
                continue
            try:
                done = subprocess.run(procs.python_cmd("marl_ros.cli", "inspect", "--repair",
                                                       str(part)),
                                      capture_output=True, text=True, timeout=300)
                lines.append((done.stdout or done.stderr).strip().splitlines()[-1])
            except (subprocess.TimeoutExpired, IndexError):
                lines.append(f"{part}: could not be repaired; `marl-ros inspect --repair "
                             f"{part}` completes it")
        return lines


def launch_command(args: argparse.Namespace) -> int:
    """`marl-ros launch`: check everything, run, stop, summarize; the exit status (0: the run
    finished and every output is complete; 128 + N after signal N; 1 otherwise)."""
    from marl_ros.errors import UserError
    from marl_ros.ros.records import new_run_id

    out, record = checked_paths(args)
    args.run_id = new_run_id()  # this run's identity, given to every node
    try:
        params, namespaces = build_params(args, out)
    except ValueError as err:
        raise UserError(str(err)) from None
    context = checked_context(args, params, namespaces)
    lock = claim_graph(args, context, namespaces)
    try:
        return _launch(args, out, record, params, namespaces, context)
    finally:
        lock.release()


def _launch(args: argparse.Namespace, out: Path, record: Path | None, params: dict[str, Any],
            namespaces: list[str], context: Any) -> int:
    """The run, once everything is checked and the graph is the run's: start, watch, stop,
    summarize; the exit status."""
    import yaml

    from marl_ros.errors import UserError

    try:
        (out / "logs").mkdir(parents=True, exist_ok=True)
        (out / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    except OSError as err:
        import rclpy

        rclpy.try_shutdown()
        raise UserError(f"--out {str(out)!r}: cannot write {err.filename}: "
                        f"{err.strerror}") from None
    with StopSignals() as signals:  # until the summary is written
        run = _Run(args, out, params, namespaces, record, context, signals)
        status = "finished"
        try:
            run.start()
            status = run.watch()
        finally:
            codes = run.stop()
            signals.stopping = False  # from here on a signal is only noted
            interrupted = signals.received
            run.supervisor.close()
            final, returns, n_episodes = dict(run.monitor.stats), list(run.monitor.returns), \
                run.monitor.n_episodes
            run.monitor.close()
        repaired = run.repair_parts()
        summary = _summary(args, run, status, codes, final, returns, n_episodes, repaired)
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    try:
        _print_summary(run, summary)
    except OSError:  # the terminal went away (SIGHUP): the summary file says it all
        pass
    if interrupted is not None:
        return 128 + interrupted
    complete = not run.recording_stopped and all(c == 0 for c in codes.values())
    return 0 if status == "finished" and complete else 1


def _summary(args: argparse.Namespace, run: _Run, status: str, codes: dict[str, int],
             final: dict[str, float], returns: list[float], n_episodes: int,
             repaired: list[str]) -> dict[str, Any]:
    """What OUT/summary.json holds."""
    summary = {
        "command": ["marl-ros", *sys.argv[1:]], "status": status, "domain": args.domain,
        "algo": args.algo, "method": args.method, "mode": args.mode, "sims": run.namespaces,
        "seed": args.seed, "run_id": args.run_id, "namespace": run.prefix or "/",
        "wall_time_s": time.monotonic() - run.started,
        "final_stats": final, "episodes_seen": n_episodes, "last_returns": returns,
        "exit_codes": codes, "refused_by_the_monitor": dict(run.monitor.rejections.counts),
        "restarts": [vars(r) for r in run.supervisor.restarts],
        "pids": {name: child.pids for name, child in run.supervisor.children.items()},
    }
    if run.record is not None:
        summary["recording"] = {"parts": [str(p) for p in run.parts],
                                "stopped": run.recording_stopped or None,
                                "repaired": repaired,
                                "lost_messages": [str(part) for part, code in
                                                  run.part_codes.items() if code == EXIT_LOST]}
    return summary


def _print_summary(run: _Run, summary: dict[str, Any]) -> None:
    """The lines a person reads at the end of a run."""
    final, returns = summary["final_stats"], summary["last_returns"]
    print(f"{summary['status']}: {_fmt(final.get('steps'), '.0f')} steps, "
          f"{_fmt(final.get('episodes'), '.0f')} episodes, mean of the last returns "
          f"{_fmt(_mean(returns))}, sum|Omega| {_fmt(final.get('omega_abs_sum'))}")
    first, last = _episode_means(run.out / "episodes.csv")
    if first is not None:
        print(f"learning: the first {first[2]} episodes: mean return {first[0]:.4g}, mean "
              f"length {first[1]:.4g} steps; the last {last[2]}: {last[0]:.4g}, "
              f"{last[1]:.4g} steps")
    refused = {"the learner": final.get("rejected") or 0,
               "this monitor": sum(summary["refused_by_the_monitor"].values())}
    if any(refused.values()):
        print("refused (not of this run, or malformed): " + ", ".join(
            f"{who} {n:.0f} messages" for who, n in refused.items() if n) +
            f" (logs/learner.log says which; run {summary['run_id']})")
    for r in run.supervisor.restarts:
        print(f"restarted {r.node} at {r.at_s:.1f} s (it exited with status {r.exit_code}): "
              f"{r.detail}")
    recording = summary.get("recording")
    if recording and recording["stopped"]:
        print(f"recording STOPPED: {recording['stopped']}")
    for line in (recording or {}).get("repaired", []):
        print(f"recording: {line}")
    if recording and recording["lost_messages"]:
        print(f"recording INCOMPLETE: the recorder fell behind and lost messages in "
              f"{', '.join(recording['lost_messages'])} ({run.out / 'logs' / 'recorder.log'} and "
              "`marl-ros inspect` give the counts per topic)")
    print(f"outputs in {run.out}/:")
    for path in (run.out / "checkpoint.npz", run.out / "episodes.csv", run.out / "summary.json",
                 run.params_path, run.out / "logs"):
        if path.exists():
            print(f"  {path}")
    if recording:
        parts = recording["parts"]
        split = f" (split in {len(parts)} parts: give them all, or their folder)" \
            if len(parts) > 1 else ""
        print(f"  recording: {', '.join(parts)}{split}")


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
