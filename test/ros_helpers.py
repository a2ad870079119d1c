"""Helpers of the ROS service tests: the nodes as child processes (always stopped, logs kept),
a probe node in the test process, the in-process reference run, and log parsing."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from recording_helpers import Processes

from marl_ros.ros import procs
from marl_ros.ros.procs import wait_for

SIM = "marl_ros.ros.sim_node"
LEARNER = "marl_ros.ros.learner_node"


def node_processes(ros_env: dict[str, str], tmp_path: Path) -> Iterator[Processes]:
    """Body of a `nodes` fixture: start children with `nodes.start(module, *args,
    name=...)`; all are stopped at the end."""
    children = Processes(ros_env, tmp_path)
    try:
        yield children
    finally:
        children.stop_all()


def start_sim(nodes: Processes, domain: str, *params: str, name: str = "sim",
              namespace: str | None = None) -> subprocess.Popen[str]:
    args = [domain, "--ros-args"]
    if namespace:
        args += ["-r", f"__ns:={namespace}"]
    for p in params:
        args += ["-p", p]
    return nodes.start(SIM, *args, name=name)


def start_learner(nodes: Processes, *params: str, name: str = "learner") -> \
        subprocess.Popen[str]:
    args = ["--ros-args"]
    for p in params:
        args += ["-p", p]
    return nodes.start(LEARNER, *args, name=name)


class Probe:
    """An rclpy node in the test process on the test's own ROS graph (own context)."""

    def __init__(self, env: dict[str, str]) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID",
                                                 "ROS_AUTOMATIC_DISCOVERY_RANGE")}
        os.environ.update({k: env[k] for k in saved})
        try:
            self.context = rclpy.Context()
            rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        self.rclpy = rclpy
        self.node = Node(f"test_probe_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin(self, seconds: float = 0.02) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def wait_for(self, condition: Callable[[], Any], timeout: float, what: str) -> Any:
        def check() -> Any:
            self.spin(0.01)
            return condition()

        return wait_for(check, timeout, what, poll=0.0)

    def close(self) -> None:
        self.node.destroy_node()
        self.executor.shutdown()
        self.rclpy.try_shutdown(context=self.context)


def probe_node(ros_env: dict[str, str]) -> Iterator[Probe]:
    """Body of a `probe` fixture."""
    p = Probe(ros_env)
    try:
        yield p
    finally:
        p.close()


def marl_ros_cli(*args: str, env: dict[str, str], timeout: float = 60.0) -> \
        subprocess.CompletedProcess[str]:
    """`marl-ros ARGS` as a user runs it (the console script of this environment), bounded.
    Past `timeout` it gets Ctrl-C, as a user would give it (a launch then stops its nodes, so
    none is left on the test's ROS domain), and the failure shows its output and, for a run
    with `--out DIR`, the tails of its nodes' logs."""
    script = Path(sys.executable).parent / "marl-ros"
    proc = procs.spawn([str(script), *args], env=env, stderr=subprocess.PIPE)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            procs.kill(proc)
            out, err = proc.communicate()
        raise AssertionError(f"marl-ros {' '.join(args)} did not end within {timeout:.0f} s; "
                             f"its output:\n{out}{err}{_node_logs(args)}") from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _node_logs(args: tuple[str, ...], lines: int = 40) -> str:
    """The last `lines` lines of each node log of the run `--out DIR` in `args`."""
    if "--out" not in args[:-1]:
        return ""
    logs = sorted((Path(args[args.index("--out") + 1]) / "logs").glob("*.log"))
    return "".join(f"\n--- {log.name} (last {lines} lines):\n"
                   + "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
                   for log in logs)


def in_process_run(domain: str, seed: int, steps: int, hyper: dict[str, Any] | None = None,
                   algo: str = "gtd", method: str = "mar", from_config: bool = True) -> \
        tuple[Any, list[float]]:
    """The in-process reference: the runner's parts (`make_env`, `build_agent`) and the seeding
    protocol of marl_ros.core.agent; returns the agent and the returns of finished episodes."""
    from marl_ros.core.agent import make_agent
    from marl_ros.experiments.config import resolve_config
    from marl_ros.experiments.runs import build_agent, features_for, make_env

    if from_config:
        cfg = resolve_config(domain, algo, run={"steps": steps})
        env = make_env(cfg)
        agent = build_agent(cfg, method, seed, env)
    else:  # the learner node's own defaults
        from marl_ros.sims import make_domain

        env = make_domain(domain)
        agent = make_agent(algo, method, features_for(env, {}), env.sub_action_sizes,
                           env.gamma, seed, **(hyper or {}))
    returns = []
    actions = agent.begin_episode(env.reset(seed=seed), env.valid_mask())
    for _ in range(steps):
        result = env.step(actions.tolist())
        actions = agent.step(result.rewards, result.state, result.terminal, result.truncated,
                             env.valid_mask())
        if actions is None:
            returns.append(agent.last_episode_return)
            actions = agent.begin_episode(env.reset(), env.valid_mask())
    return agent, returns


def checkpoint_steps(path: Path) -> int:
    """Total steps recorded in a learner checkpoint (0 while there is none)."""
    from marl_ros.core.agent import Agent

    if not path.exists():
        return 0
    return int(Agent.load(path).total_steps)


def stopped_steps(log: str) -> int:
    """The step count of a node's final 'stopped after N steps' log line."""
    found = re.findall(r"stopped (?:\([^)]*\) )?after (\d+) steps", log)
    assert found, f"no final log line in:\n{log}"
    return int(found[-1])


def rejection_counts(log: str, what: str) -> dict[str, int]:
    """The per-kind counts of a node's final 'rejected <what>: kind: n, ...' log line."""
    found = re.findall(rf"rejected {what}: ([^;]*)", log)
    assert found, f"no rejection summary in:\n{log}"
    if found[-1].strip() == "none":
        return {}
    return {k.strip(): int(v) for k, v in (part.split(":") for part in found[-1].split(","))}


def same_arrays(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b))


def wait_until(condition: Callable[[], Any], timeout: float, what: str) -> Any:
    return wait_for(condition, timeout, what, poll=0.05)


def process_ids() -> list[int]:
    """Every process of the machine but this one (from /proc)."""
    return [int(p) for p in os.listdir("/proc") if p.isdigit() and int(p) != os.getpid()]


def cmdline(pid: int) -> str:
    """The command line of `pid`, its arguments joined by spaces ('' when it is gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""
