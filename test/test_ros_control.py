"""Runtime control of the learner over real DDS (msg_docs/learner_control.md): its services at
step boundaries (deterministic), its runtime parameters (accepted, refused with the ParamSpec's
message, read-only ones), the per-domain defaults chosen from sim_info, divergence as one
error while commands go on, /diagnostics of the learner and the sims, and the wait for a sim.
Sims and learners are child processes; the probe node in the test process calls the services
and sets the parameters with rclpy's own clients."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from control_helpers import Diagnostics, Params, Relay, call
from diagnostic_msgs.msg import DiagnosticStatus
from ros_helpers import LEARNER, in_process_run, same_arrays, start_sim, wait_until
from std_msgs.msg import Float64MultiArray

from marl_ros.core.agent import Agent
from marl_ros.ros import messages, topics
from marl_ros.ros.procs import stop

pytestmark = pytest.mark.timeout(240)

RELAYED_STEPS = 1200
# (n-th distinct observation of the sim, the service calls made while it is held)
SCRIPT = (
    (300, (("set_learning", False), ("save_checkpoint", None))),
    (600, (("set_learning", True),)),
    (900, (("reset", None), ("save_checkpoint", None))),
)


def start_learner(nodes, namespace: str, *params: str, name: str):
    args = ["--ros-args", "-r", f"__ns:={namespace}"]
    for p in params:
        args += ["-p", p]
    return nodes.start(LEARNER, *args, name=name)


def relayed_run(nodes, probe, tmp_path: Path, run: str) -> dict:
    """A gridworld lockstep run through a Relay, with SCRIPT's calls at its steps."""
    sim_ns, link_ns = f"/{run}_sim", f"/{run}_link"
    checkpoint = tmp_path / f"{run}.npz"
    relay = Relay(probe, sim_ns, link_ns)
    start_sim(nodes, "gridworld", "seed:=4", name=f"{run}_sim", namespace=sim_ns)
    learner = start_learner(nodes, f"/{run}", f"sims:=['{link_ns}']", "seed:=4",
                            f"max_steps:={RELAYED_STEPS}", f"checkpoint:={checkpoint}",
                            "checkpoint_every:=0", name=f"{run}_learner")
    answers, snapshots = [], []
    for count, calls in SCRIPT:
        relay.pause_at(count)
        probe.wait_for(lambda: relay.held is not None, 60, f"observation {count} of {run}")
        for service, data in calls:
            answers.append(call(probe, f"/{run}/learner/{service}", data))
            if service == "save_checkpoint":
                snapshots.append(Agent.load(checkpoint))
        relay.resume()
    probe.wait_for(lambda: learner.poll() is not None, 120, f"the learner of {run} to finish")
    assert learner.returncode == 0, nodes.log(learner)
    return {"answers": answers, "snapshots": snapshots, "final": Agent.load(checkpoint),
            "log": nodes.log(learner), "relay": relay, "checkpoint": str(checkpoint)}


def test_services_act_at_step_boundaries_and_keep_lockstep_deterministic(nodes, probe,
                                                                         tmp_path):
    runs = [relayed_run(nodes, probe, tmp_path, run) for run in ("a", "b")]
    a, b = runs
    for run in runs:
        assert all(answer.success for answer in run["answers"]), run["answers"]
    messages_a = [x.message.replace(a["checkpoint"], "CKPT") for x in a["answers"]]
    messages_b = [x.message.replace(b["checkpoint"], "CKPT") for x in b["answers"]]
    assert messages_a == messages_b  # the same steps in both runs
    deploy, _, learn, reset, _ = messages_a
    assert deploy.startswith("deploy (greedy, no updates, no exploration) from step ")
    assert learn == "learning from step " + deploy.rsplit(" ", 1)[1]  # no update meanwhile
    assert reset.startswith("a fresh Theta and Omega at step ")
    for logged in (f"set_learning false: {deploy}", f"set_learning true: {learn}",
                   f"reset: {reset}"):
        assert logged in a["log"], logged  # each logged with its step
    assert same_arrays(a["final"].theta, b["final"].theta)
    assert same_arrays(a["final"].omega, b["final"].omega)
    assert a["final"].total_steps == RELAYED_STEPS
    assert a["final"].theta.any()

    # deploy: each command of observations 300..599 is greedy in the Theta saved at 300
    frozen = a["snapshots"][0]
    deployed = list(a["relay"].seen)[299:599]
    checked = 0
    for key in deployed:
        if key not in a["relay"].exchanges:
            continue  # a terminal observation: no command
        obs, cmd = a["relay"].exchanges[key]
        q = frozen.learner.q_values(frozen.features(obs.state))
        legal = frozen.learner.legal_array(obs.masks)
        best = np.where(legal, q, -np.inf).max(axis=1)
        assert all(q[i, action] == best[i] and legal[i, action]
                   for i, action in enumerate(cmd.actions)), (key, q, cmd.actions)
        checked += 1
    assert checked > 250
    # reset: a fresh Theta (zeros) and Omega (I/N)
    fresh = a["snapshots"][1]
    assert not fresh.theta.any() and same_arrays(fresh.omega, np.eye(2) / 2)


def test_runtime_parameters_are_checked_by_their_spec_and_applied(nodes, probe, tmp_path):
    checkpoint = tmp_path / "learner.npz"
    start_sim(nodes, "gridworld", "seed:=2", namespace="/params")
    learner = start_learner(nodes, "/params", f"checkpoint:={checkpoint}",
                            "checkpoint_every:=0", name="learner")
    stats: list[dict] = []
    probe.node.create_subscription(Float64MultiArray, "/params/learner_stats",
                                   lambda m: stats.append(messages.decode_stats(m)),
                                   topics.STREAM_QOS)
    probe.wait_for(lambda: stats and stats[-1]["steps"] > 100, 60, "the learner to learn")
    params = Params(probe, "/params/learner")
    assert params.get("alpha") == 0.1
    refused = {
        ("alpha", -1.0): "parameter 'alpha' must be a number in (0, inf), got -1.0",
        ("epsilon", 1.5): "parameter 'epsilon' must be a number in [0, 1], got 1.5",
        ("publish_every", 0): "parameter 'publish_every' must be an integer in [1, inf), got 0",
        ("stats_rate_hz", 0.0): "parameter 'stats_rate_hz' must be a number in (0, 100], got 0.0",
        ("epsilon", 0): "parameter 'epsilon' must be a double (write 0.0, not 0): a number in "
                        "[0, 1], got 0",
        ("publish_every", 7.0): "parameter 'publish_every' must be an integer (write 7, not "
                                "7.0): an integer in [1, inf), got 7.0",
        ("alpha", "fast"): "parameter 'alpha' must be a double: a number in (0, inf), got "
                           "'fast'",
    }
    for (name, value), reason in refused.items():
        result = params.set(name, value)
        assert not result.successful and result.reason == reason, (name, result)
    for name, value in (("seed", 3), ("omega_floor", 0.01), ("algo", "gq")):
        result = params.set(name, value)
        assert not result.successful and "read-only" in result.reason, (name, result)
        assert params.describe(name).read_only
        assert "read-only" in params.describe(name).description
    assert not params.describe("alpha").read_only
    assert "runtime" in params.describe("alpha").description
    accepted = {"alpha": 0.05, "epsilon": 0.0, "lambda1": 1e-3, "lambda2": 2e-3,
                "publish_every": 7, "stats_rate_hz": 20.0, "checkpoint_every": 50}
    for name, value in accepted.items():
        assert params.set(name, value).successful, name
        assert params.get(name) == value
    wait_until(checkpoint.exists, 30, "a checkpoint every 50 steps")
    before = len(stats)
    probe.wait_for(lambda: len(stats) >= before + 20, 5.0, "learner_stats at 20 Hz")
    saved = Agent.load(checkpoint).learner
    assert (saved.alpha, saved.epsilon, saved.lambda1, saved.lambda2) == (0.05, 0.0, 1e-3, 2e-3)
    assert stop(learner) == 0
    log = nodes.log(learner)
    assert "parameter alpha: 0.1 -> 0.05 at step " in log
    assert "parameter checkpoint_every: 0 -> 50 at step " in log


def test_reset_goes_back_to_resume_from(nodes, probe, tmp_path):
    resumed = tmp_path / "resumed.npz"
    agent, _ = in_process_run("gridworld", 1, 500)
    agent.save(resumed)
    checkpoint = tmp_path / "learner.npz"
    start_sim(nodes, "gridworld", "seed:=1", namespace="/resume")
    learner = start_learner(nodes, "/resume", f"resume_from:={resumed}",
                            f"checkpoint:={checkpoint}", "checkpoint_every:=100",
                            name="learner")
    wait_until(lambda: checkpoint.exists() and Agent.load(checkpoint).total_steps >= 800, 60,
               "300 steps after the resumed 500")
    assert not same_arrays(Agent.load(checkpoint).theta, agent.theta)
    assert call(probe, "/resume/learner/set_learning", False).success  # nothing learned next
    answer = call(probe, "/resume/learner/reset")
    assert answer.success and answer.message.startswith(f"Theta and Omega of {resumed} at step")
    assert call(probe, "/resume/learner/save_checkpoint").success
    back = Agent.load(checkpoint)
    assert same_arrays(back.theta, agent.theta) and same_arrays(back.omega, agent.omega)
    assert stop(learner) == 0


def test_a_learner_without_hyper_parameters_uses_the_configuration_of_the_sims_domain(
        nodes, tmp_path):
    steps, seed = 1000, 3
    learners = {}
    for domain in ("gridworld", "pst", "helicopter"):
        ns = f"/defaults_{domain}"
        start_sim(nodes, domain, f"seed:={seed}", name=f"{domain}_sim", namespace=ns)
        learners[domain] = start_learner(nodes, ns, f"seed:={seed}", f"max_steps:={steps}",
                                         f"checkpoint:={tmp_path / domain}.npz",
                                         name=f"{domain}_learner")
    for domain, learner in learners.items():
        assert nodes.finish(learner, 120) == 0, nodes.log(learner)
        log = nodes.log(learner)
        assert f"settings from configs/{domain}.yaml: " in log, log
        assert "[ERROR]" not in log and "diverged" not in log
        ros = Agent.load(tmp_path / f"{domain}.npz")
        agent, _ = in_process_run(domain, seed, steps)  # marl-ros launch's configuration
        assert same_arrays(ros.theta, agent.theta) and same_arrays(ros.omega, agent.omega)
        assert ros.learner.config() == agent.learner.config()
    helicopter = Agent.load(tmp_path / "helicopter.npz")
    assert (helicopter.learner.alpha, helicopter.learner.epsilon) == (0.01, 0.05)
    assert helicopter.features.spec()["centers"] == 9
    assert np.isfinite(helicopter.theta).all()


def test_divergence_is_one_error_the_commands_go_on_and_a_reset_recovers(nodes, probe,
                                                                          tmp_path):
    checkpoint = tmp_path / "learner.npz"
    diagnostics = Diagnostics(probe)
    observations: list[bytes] = []
    probe.node.create_subscription(Float64MultiArray, "/div/observation", observations.append,
                                   topics.STEP_QOS, raw=True)
    start_sim(nodes, "helicopter", namespace="/div")
    learner = start_learner(nodes, "/div", "alpha:=0.1", f"checkpoint:={checkpoint}",
                            name="learner")
    probe.wait_for(lambda: "the learner diverged" in nodes.log(learner), 60, "divergence")
    seen = len(observations)
    probe.wait_for(lambda: len(observations) > seen + 200, 30, "commands after the divergence")

    def level(wanted: bytes) -> bool:
        status = diagnostics.latest.get("/div/learner")
        return status is not None and status.level == wanted

    probe.wait_for(lambda: level(DiagnosticStatus.ERROR), 10, "diagnostics ERROR")
    values = diagnostics.values("/div/learner")
    assert values["state"] == "diverged" and values["diverged"].startswith("at step ")
    refused = call(probe, "/div/learner/set_learning", True)
    assert not refused.success and "~/reset" in refused.message
    assert call(probe, "/div/learner/save_checkpoint").success
    kept = Agent.load(checkpoint)
    assert np.isfinite(kept.theta).all() and np.isfinite(kept.omega).all()

    assert Params(probe, "/div/learner").set("alpha", 0.01).successful
    answer = call(probe, "/div/learner/reset")
    assert answer.success and "divergence cleared" in answer.message
    probe.wait_for(lambda: level(DiagnosticStatus.OK)
                   and diagnostics.values("/div/learner")["state"] == "learning", 10,
                   "diagnostics OK after the reset")
    values = diagnostics.values("/div/learner")
    assert float(values["checkpoint age (s)"]) >= 0.0 and values["diverged"] == "no"
    assert stop(learner) == 0
    log = nodes.log(learner)
    assert log.count("[ERROR]") == 1, log
    assert "likely cause: the step size alpha 0.1 is too large for these features" in log
    assert "RuntimeWarning" not in log and "overflow" not in log
    assert np.isfinite(Agent.load(checkpoint).theta).all()


def test_diagnostics_of_a_sim_and_a_learner_that_waits_for_a_sim(nodes, probe):
    diagnostics = Diagnostics(probe)
    lonely = start_learner(nodes, "/lonely", "sims:=['/nobody']", name="lonely")
    sim = start_sim(nodes, "gridworld", namespace="/diag")
    seen: list[messages.Observation] = []
    probe.node.create_subscription(
        Float64MultiArray, "/diag/observation",
        lambda m: seen.append(messages.decode_observation(m)), topics.STEP_QOS, raw=True)
    command_pub = probe.node.create_publisher(Float64MultiArray, "/diag/command",
                                              topics.STEP_QOS)
    probe.wait_for(lambda: seen, 30, "the sim's first observation")
    first = seen[0]
    encoder = messages.CommandEncoder(first.spec.sub_action_names)
    answer = encoder.serialize(first.session, first.episode, first.step, np.array([1, 1]))
    command_pub.publish(answer)
    probe.wait_for(lambda: any(o.step == 1 for o in seen), 10, "step 1")
    command_pub.publish(answer)  # the same answer again: harmless, ignored
    command_pub.publish(Float64MultiArray(data=[1.0]))  # garbage: a rejection

    def sim_values() -> dict[str, str]:
        return diagnostics.values("/diag/gridworld_sim") \
            if "/diag/gridworld_sim" in diagnostics.latest else {}

    probe.wait_for(lambda: sim_values().get("rejected layout") == "1", 15, "sim diagnostics")
    values = sim_values()
    assert values["steps"] == "1" and values["rejected"] == "1"
    assert values["ignored duplicate (harmless)"] == "1" and values["domain"] == "gridworld"
    probe.wait_for(lambda: "waiting for a learner" in
                   diagnostics.latest["/diag/gridworld_sim"].message, 15, "sim WARN")
    assert diagnostics.latest["/diag/gridworld_sim"].level == DiagnosticStatus.WARN

    probe.wait_for(lambda: "waiting for a sim on /nobody (5 s): nothing on /nobody/observation"
                   in nodes.log(lonely), 20, "the waiting log line")
    probe.wait_for(lambda: "/lonely/learner" in diagnostics.latest and
                   diagnostics.latest["/lonely/learner"].message.startswith("waiting"), 5,
                   "the learner's diagnostics")
    status = diagnostics.latest["/lonely/learner"]
    assert status.level == DiagnosticStatus.WARN
    assert status.message.startswith("waiting for a sim on /nobody")
    assert diagnostics.values("/lonely/learner")["sim /nobody"].startswith("waiting")
    assert stop(lonely) == 0 and stop(sim, signal.SIGTERM) == 0
    assert "no episode finished" in nodes.log(lonely)
    assert "last return nan" not in nodes.log(lonely)
    assert ("rejected commands: layout: 1; ignored repeats (harmless): duplicate: 1"
            in nodes.log(sim))

