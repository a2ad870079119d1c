"""Lockstep speed of the ROS service against its ceiling, measured side by side in one run.

    .venv/bin/python bench/ros_loop.py [--domain gridworld] [--steps 6000] [--rounds 5]

- ceiling: a bare rclpy ping-pong between two processes of messages of exactly the sizes and
  layouts of the domain's observation (ping) and command (pong), same QoS and executor, no work;
- service: the sim node and the learner node (default gtd/mar) in lockstep, two processes; steps
  per second from the learner's own statistics topic, after a warm-up.

Both move serialized messages (raw publish / raw subscription), as the nodes do; the ping-pong
echoes a sequence number so that exactly one message is in flight. Rounds alternate between the
two so that machine load affects both alike; the medians, their ratio and the median of the
rounds' own ratios (each round's pair is measured seconds apart) are printed (target: ratio
>= 0.7). For reference, a ping-pong of rclpy message objects (what a plain rclpy loop
does) with the EventsExecutor the nodes use, and once with the SingleThreadedExecutor.
`--pin` places ping and sim on CPU 0, pong and learner on CPU 1.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl_ros.ros import procs  # noqa: E402

PING, PONG = "bench_ping", "bench_pong"


# ----- the bare ping-pong (child processes) -----------------------------------------------------


def _messages(domain: str) -> tuple[bytes, bytes, int, int]:
    """The domain's first observation and a command, serialized exactly as the nodes send
    them, and the byte offsets of their step id (where the ping-pong keeps its sequence)."""
    import numpy as np

    from marl_ros.ros import contract as ifc
    from marl_ros.sims import make_domain

    env = make_domain(domain)
    spec = ifc.ObservationSpec(tuple(env.state_labels), tuple(env.sub_action_names),
                               tuple(env.sub_action_sizes),
                               tuple(tuple(c) for c in env.sub_action_choices))
    obs_enc = ifc.ObservationEncoder(spec)
    cmd_enc = ifc.CommandEncoder(spec.sub_action_names)
    obs = obs_enc.serialize(1, 0, 0, False, False, env.reset(seed=0),
                            np.zeros(spec.n_sub_actions), env.valid_mask())
    cmd = cmd_enc.serialize(1, 0, 0, [0] * spec.n_sub_actions)
    step_at = 2 * 8  # header[session, episode, step]: the third value
    return (obs, cmd, len(obs_enc.record.prefix) + step_at,
            len(cmd_enc.record.prefix) + step_at)


def _run_role(role: str, domain: str, trips: int, warmup: int, variant: str) -> int:
    """One side of the ping-pong. `variant`: raw (serialized bytes, as the nodes move them),
    typed (rclpy message objects), single (typed, SingleThreadedExecutor)."""
    import rclpy
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message

    from marl_ros.ros import contract as ifc
    from marl_ros.ros.node_common import make_executor, spin_until

    rclpy.init()
    node = Node(role)
    obs_raw, cmd_raw, obs_at, cmd_at = _messages(domain)
    raw = variant == "raw"
    obs_msg = deserialize_message(obs_raw, ifc.Float64MultiArray)
    cmd_msg = deserialize_message(cmd_raw, ifc.Float64MultiArray)
    done = {"flag": False}
    if role == "pong":
        pub = node.create_publisher(ifc.Float64MultiArray, PONG, ifc.STEP_QOS)

        def answer(msg: ifc.Float64MultiArray | bytes) -> None:
            if raw:  # echo the sequence number in the command's step slot
                pub.publish(cmd_raw[:cmd_at] + msg[obs_at:obs_at + 8] + cmd_raw[cmd_at + 8:])
            else:
                cmd_msg.data[2] = msg.data[2]
                pub.publish(cmd_msg)

        node.create_subscription(ifc.Float64MultiArray, PING, answer, ifc.STEP_QOS, raw=raw)
    else:
        import struct

        pub = node.create_publisher(ifc.Float64MultiArray, PING, ifc.STEP_QOS)
        state = {"seq": 0, "sent": 0.0, "t0": 0.0}

        def send() -> None:
            state["sent"] = time.monotonic()
            if raw:
                pub.publish(obs_raw[:obs_at] + struct.pack("d", state["seq"])
                            + obs_raw[obs_at + 8:])
            else:
                obs_msg.data[2] = float(state["seq"])
                pub.publish(obs_msg)

        def reply(msg: ifc.Float64MultiArray | bytes) -> None:
            seq = struct.unpack_from("d", msg, cmd_at)[0] if raw else msg.data[2]
            if seq != state["seq"] or done["flag"]:
                return  # a duplicate from a kick: keep exactly one message in flight
            state["seq"] += 1
            if state["seq"] == warmup:
                state["t0"] = time.perf_counter()
            elif state["seq"] == warmup + trips:
                rate = trips / (time.perf_counter() - state["t0"])
                print(f"RATE {rate:.1f}", flush=True)
                done["flag"] = True
                return
            send()

        node.create_subscription(ifc.Float64MultiArray, PONG, reply, ifc.STEP_QOS, raw=raw)

        def kick() -> None:  # start, and restart if the first message was lost in discovery
            if state["seq"] == 0 and time.monotonic() - state["sent"] > 0.2 and \
                    pub.get_subscription_count() > 0:
                send()

        node.create_timer(0.05, kick)
    if variant == "single":
        from rclpy.executors import SingleThreadedExecutor

        executor = SingleThreadedExecutor()
    else:
        executor = make_executor()
    executor.add_node(node)
    spin_until(executor, lambda: done["flag"], timeout=120.0)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


PIN: list[list[str]] = [[], []]  # command prefixes placing the two processes (--pin)


def ping_pong(env: dict[str, str], domain: str, trips: int, variant: str = "raw") -> float:
    me = [sys.executable, __file__, "--domain", domain, "--steps", str(trips),
          "--variant", variant, "--role"]
    pong = procs.spawn(PIN[1] + me + ["pong"], env=env)
    ping = procs.spawn(PIN[0] + me + ["ping"], env=env)
    try:
        out, _ = ping.communicate(timeout=180)
    finally:
        procs.stop(ping)
        procs.stop(pong)
    for line in out.splitlines():
        if line.startswith("RATE "):
            return float(line.split()[1])
    raise RuntimeError(f"ping-pong gave no rate:\n{out}")


# ----- the service --------------------------------------------------------------------------------


class _Output:
    """Drains a child's output in a thread (so that it never blocks on a full pipe), keeping
    its lines; `wait_for(starts)` returns the first line that contains one of `starts`."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        self._new = threading.Condition()
        threading.Thread(target=self._drain, args=(proc,), daemon=True).start()

    def _drain(self, proc: subprocess.Popen[str]) -> None:
        for line in proc.stdout or ():
            with self._new:
                self.lines.append(line.rstrip())
                self._new.notify_all()

    def wait_for(self, starts: tuple[str, ...], timeout: float) -> str:
        deadline = time.monotonic() + timeout
        with self._new:
            while True:
                for line in self.lines:
                    if any(s in line for s in starts):
                        return line
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError(f"the learner did not say {starts[0]!r} within "
                                       f"{timeout} s")
                self._new.wait(left)


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of process `pid` so far (from /proc; 0.0 where there is none)."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def service(env: dict[str, str], domain: str, steps: int, warmup: int,
            compiled: bool = True) -> tuple[float, float, float]:
    """Lockstep steps per second of sim node + learner node, from the arrival times of the
    learner's statistics (published at 20 Hz here) between `warmup` and `warmup + steps`.
    The sim starts once the learner's compiled steps are loaded (`compiled`), or at once
    with `-p compiled:=false` (the Python path). Returns (steps/s, learner CPU us per step,
    sim CPU us per step), the CPU from /proc over the same window. This process must already
    have the ROS environment of `env`."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from marl_ros.ros import contract as ifc

    total = warmup + steps
    samples: list[tuple[float, float, float, float]] = []
    pids: dict[str, int] = {}
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node("bench_monitor", context=context)  # before the nodes start: no discovery race

    def on_stats(msg: ifc.Float64MultiArray) -> None:
        steps_now = ifc.decode_stats(msg)["steps"]
        if warmup <= steps_now < total:
            samples.append((time.perf_counter(), steps_now, _cpu_seconds(pids["learner"]),
                            _cpu_seconds(pids.get("sim", 0))))

    stats_sub = node.create_subscription(ifc.Float64MultiArray, ifc.LEARNER_STATS, on_stats,
                                         ifc.STREAM_QOS)
    monitor = SingleThreadedExecutor(context=context)
    monitor.add_node(node)
    learner = procs.spawn(PIN[1] + [sys.executable, "-m", "marl_ros.ros.learner_node", "--ros-args",
                           "-p", f"max_steps:={total}", "-p", "stats_rate_hz:=20.0",
                           "-p", "seed:=0", "-p", f"compiled:={str(compiled).lower()}"],
                          env=env)
    pids["learner"] = learner.pid
    output = _Output(learner)
    sim = None
    try:
        if compiled:  # the kernels load in the background: measure once they run
            line = output.wait_for(("compiled learner steps ready",
                                    "learning on the Python path"), 300.0)
            if "Python path" in line:
                raise RuntimeError(f"the learner runs the Python path: {line}")
        # the sim only once this monitor hears the learner: a fast run can be over before a
        # late discovery (a round of 7,000 steps took 2.6 s and left no statistics here)
        def matched() -> bool:
            monitor.spin_once(timeout_sec=0.05)
            return stats_sub.get_publisher_count() >= 1 or learner.poll() is not None

        procs.wait_for(matched, 60.0, "the monitor to match the learner's statistics", poll=0.0)
        if learner.poll() is not None:
            raise RuntimeError("the learner ended before the sim started; its output:\n"
                               + "\n".join(output.lines[-20:]))
        sim = procs.spawn(PIN[0] + [sys.executable, "-m", "marl_ros.ros.sim_node", domain,
                                    "--ros-args", "-p", "seed:=0"], env=env)
        pids["sim"] = sim.pid
        deadline = time.monotonic() + 300
        while learner.poll() is None and time.monotonic() < deadline:
            monitor.spin_once(timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        procs.stop(learner)
        if sim is not None:
            procs.stop(sim)
    if len(samples) < 2:
        raise RuntimeError("the learner published too few statistics to measure a rate; its "
                           "output:\n" + "\n".join(output.lines[-20:]))
    (t0, s0, l0, m0), (t1, s1, l1, m1) = samples[0], samples[-1]
    return (s1 - s0) / (t1 - t0), 1e6 * (l1 - l0) / (s1 - s0), 1e6 * (m1 - m0) / (s1 - s0)


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--domain", default="gridworld", choices=("gridworld", "pst",
                                                                   "helicopter"))
    parser.add_argument("--steps", type=int, default=6000, help="measured steps per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--pin", action="store_true",
                        help="run ping and sim on CPU 0, pong and learner on CPU 1 (taskset), "
                        "so that both measurements have the same placement")
    parser.add_argument("--role", choices=("ping", "pong"), help=argparse.SUPPRESS)
    parser.add_argument("--variant", default="raw", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role:
        return _run_role(args.role, args.domain, args.steps, 500, args.variant)
    if args.pin:
        PIN[0][:], PIN[1][:] = ["taskset", "-c", "0"], ["taskset", "-c", "1"]
    with procs.DomainLease() as lease:
        for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            os.environ[key] = lease.env[key]
        ceilings, rates, typed, python, cpu, py_cpu = [], [], [], [], [], []
        for r in range(args.rounds):
            ceilings.append(ping_pong(lease.env, args.domain, args.steps, "raw"))
            rate, learner_us, sim_us = service(lease.env, args.domain, args.steps, warmup=2000)
            rates.append(rate)
            cpu.append((learner_us, sim_us))
            rate, learner_us, sim_us = service(lease.env, args.domain, args.steps, warmup=2000,
                                               compiled=False)
            python.append(rate)
            py_cpu.append((learner_us, sim_us))
            typed.append(ping_pong(lease.env, args.domain, args.steps, "typed"))
            print(f"round {r + 1}: ping-pong {ceilings[-1]:6.0f}/s (typed {typed[-1]:6.0f}/s)  "
                  f"sim+learner {rates[-1]:6.0f} steps/s, ratio {rates[-1] / ceilings[-1]:.2f}, "
                  f"CPU us/step learner {cpu[-1][0]:4.0f} sim {cpu[-1][1]:4.0f}  |  Python "
                  f"learner {python[-1]:6.0f} steps/s, ratio {python[-1] / ceilings[-1]:.2f}, "
                  f"CPU learner {py_cpu[-1][0]:4.0f} sim {py_cpu[-1][1]:4.0f}", flush=True)
        single = ping_pong(lease.env, args.domain, args.steps, "single")
    c, s, t, py = (statistics.median(x) for x in (ceilings, rates, typed, python))
    # each round's two measurements are seconds apart: their ratio is the paired one
    paired = statistics.median(r / p for r, p in zip(rates, ceilings, strict=True))
    placement = "pinned to CPUs 0 and 1" if args.pin else "placed by the OS"
    print(f"\n{args.domain}, lockstep, 2 processes ({placement}), {args.steps} steps per "
          f"round, {args.rounds} rounds, medians:")
    print(f"  bare rclpy ping-pong of the same serialized messages (ceiling): {c:7.0f} "
          "round trips/s")
    print(f"  sim node + learner node (gtd/mar, learning every step):       {s:7.0f} steps/s")
    print(f"  the same with the learner on the Python path (compiled:=false): {py:7.0f} "
          f"steps/s (ratio {py / c:.2f})")
    for label, values in (("compiled learner", cpu), ("Python learner  ", py_cpu)):
        learner_us = statistics.median(v[0] for v in values)
        sim_us = statistics.median(v[1] for v in values)
        print(f"  CPU per step, {label}: learner process {learner_us:5.0f} us, sim process "
              f"{sim_us:5.0f} us (medians; all threads, DDS's included)")
    print(f"  ratio of the medians: {s / c:.2f}; median of the rounds' ratios (paired): "
          f"{paired:.2f}  (target >= 0.70)")
    print("  for reference, bare ping-pong of rclpy message objects: "
          f"{t:7.0f}/s with the EventsExecutor, {single:7.0f}/s with the SingleThreadedExecutor")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except subprocess.TimeoutExpired as err:
        print(f"timed out: {err}", file=sys.stderr)
        sys.exit(1)
