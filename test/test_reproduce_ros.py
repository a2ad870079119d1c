"""End to end: a short lockstep ROS run of the Fig. 1(b) setup (PST, GTD with the learned
relationship, paper.yaml's features and hyper-parameters) gives the in-process runner's curve
points.

Sim and learner are separate processes over real DDS, one pair per curve point in its own
namespace; each learner stops at that point's step count and writes its checkpoint, which is
evaluated with the runner's own greedy evaluation and must equal `run_seed`'s record there."""

from __future__ import annotations

import json
from typing import Any

from ros_helpers import LEARNER, SIM, same_arrays

from marl_ros.core.agent import Agent
from marl_ros.experiments.reproduce.plan import figure_config, load_paper
from marl_ros.experiments.runs import evaluate_greedy, run_seed

SEED = 3
RUN = {"steps": 900, "eval_every": 300, "eval_episodes": 3, "eval_max_steps": 200}


def ros_value(value: Any) -> str:
    """A parameter value as `-p name:=value` parses it back to the same type."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        text = repr(value)
        mantissa, e, exponent = text.partition("e")
        return f"{mantissa}.0e{exponent}" if e and "." not in mantissa else text
    return str(value)


def test_lockstep_ros_run_gives_the_runners_fig1b_curve_points(nodes, tmp_path):
    cfg = figure_config(load_paper(), "fig1b", method="mar", run=RUN)
    assert cfg["domain"] == "pst" and cfg["algo"] == "gtd"
    reference = run_seed(cfg, "mar", SEED)
    points = {r["step"]: r for r in reference.records}
    assert sorted(points) == [0, 300, 600, 900]

    learners = {}
    for step in (300, 600, 900):
        ns = f"/fig1b_at_{step}"
        sim_args = [cfg["domain"], "--ros-args", "-r", f"__ns:={ns}", "-p", f"seed:={SEED}"]
        for name, value in cfg["domain_params"].items():
            sim_args += ["-p", f"{name}:={ros_value(value)}"]
        nodes.start(SIM, *sim_args, name=f"sim_{step}")
        params = {"algo": cfg["algo"], "method": "mar", "seed": SEED, "max_steps": step,
                  "checkpoint": str(tmp_path / f"at_{step}.npz"), "checkpoint_every": 0,
                  **cfg["hyper"]}
        learner_args = ["--ros-args", "-r", f"__ns:={ns}"]
        for name, value in params.items():
            learner_args += ["-p", f"{name}:={ros_value(value)}"]
        if cfg["features"]:  # the figure's basis, as the node's features parameters
            rest = json.dumps({k: v for k, v in cfg["features"].items() if k != "name"})
            learner_args += ["-p", f"features:={cfg['features']['name']}",
                             "-p", f"features_params:='{rest}'"]  # a YAML string
        learners[step] = nodes.start(LEARNER, *learner_args, name=f"learner_{step}")

    for step, proc in learners.items():
        assert nodes.finish(proc, timeout=90) == 0, nodes.log(proc)
        ros = Agent.load(tmp_path / f"at_{step}.npz")
        assert ros.total_steps == step
        ret, length = evaluate_greedy(ros, cfg["domain"], cfg["domain_params"], seed=SEED,
                                      episodes=cfg["eval_episodes"],
                                      max_steps=cfg["eval_max_steps"])
        assert (ret, length) == (points[step]["eval_return"], points[step]["eval_length"]), step
        omega_sum = float(abs(ros.omega).sum())
        assert omega_sum == points[step]["omega_abs_sum"], step
    final = Agent.load(tmp_path / "at_900.npz")
    assert same_arrays(final.theta, reference.theta)
    assert final.theta.any() and points[900]["omega_abs_sum"] > 1.0  # it learned something
