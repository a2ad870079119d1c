"""Runtime control of the learner node (msg_docs/learner_control.md): its three services, its
runtime parameters, learning on and off, divergence as an error, the wait for sims, and its
`/diagnostics` status. `LearnerControl` is the part of `LearnerNode` that does this; the node
itself turns observations into commands.

Services (std_srvs):

- `~/save_checkpoint` (Trigger): write the checkpoint now;
- `~/set_learning` (SetBool): false is deploy (the greedy policy, no updates, no exploration;
  commands keep flowing), true learns again;
- `~/reset` (Trigger): a fresh Theta and Omega (or those of `resume_from`).

Runtime parameters (`ros2 param set`): RUNTIME_PARAMS, validated by their ParamSpec (the same
refusal as at start) in an on-set callback and applied after it. Every other parameter is
read-only (its description says why); the learner's other hyper-parameters become read-only
when the learner is built from the first observation.

All of it runs on the node's one executor thread, between two observations, so in lockstep it
takes effect at a step boundary: after the update of step N (the number it is logged with) and
before the next observation is acted on. The same calls at the same steps give the same run.
After a switch (learning on or off, a reset, a divergence) each sim stream joins its episode at
its next observation, without learning from the step across the switch.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.parameter import Parameter
from std_srvs.srv import SetBool, Trigger

from marl_ros.core import omega as om
from marl_ros.core.agent import Agent, evaluation_rng
from marl_ros.core.deploy import FrozenPolicy
from marl_ros.core.divergence import DivergenceWatch, likely_cause
from marl_ros.core.fast.background import BackgroundSteps
from marl_ros.core.learners import ALGOS, learner_params, make_learner
from marl_ros.core.params import ParamSpec
from marl_ros.ros import diagnostics
from marl_ros.ros.node_common import descriptor, wrong_type

#: parameters that `ros2 param set` may change while the learner runs
RUNTIME_PARAMS = ("epsilon", "alpha", "lambda1", "lambda2", "publish_every", "stats_rate_hz",
                  "checkpoint_every")
#: why a parameter is read-only (its descriptor's description says it)
READ_ONLY_WHY = {
    "algo": "it chooses the learner, built once (~/reset rebuilds the same)",
    "seed": "the learner's generator is seeded when it is built",
    "features": "the feature basis is fixed when the learner is built",
    "features_params": "the feature basis is fixed when the learner is built",
    "gamma": "the discount is fixed when the learner is built",
    "sims": "the sims' topics are subscribed at start",
    "mode": "the acceptance of observations is set up at start",
    "checkpoint": "read at start",
    "resume_from": "read at start (~/reset goes back to it)",
}
BUILT_WHY = "fixed when the learner was built from the first observation"
#: the first 'waiting for a sim' log line after this many seconds, then at doubling intervals
WAIT_FIRST_LOG = 5.0
WAIT_MAX_INTERVAL = 60.0
#: every learner's hyper-parameters
HYPER_NAMES = frozenset(spec.name for algo in ALGOS for spec in learner_params(algo))


def describe(spec: ParamSpec, built: bool = False) -> ParameterDescriptor:
    """The ROS descriptor of a learner parameter: runtime parameters are writable and carry
    their range in words only (so that every value of the right type reaches the on-set
    callback and is refused, if it is, with the ParamSpec's message); the others say why they
    are read-only. Hyper-parameters other than the runtime ones stay writable until the
    learner is built (`built`: the descriptor after that)."""
    desc = descriptor(spec)
    if spec.name in RUNTIME_PARAMS:
        desc.read_only = False
        desc.floating_point_range, desc.integer_range = [], []
        desc.description += " (runtime: ros2 param set)"
    elif spec.name in READ_ONLY_WHY or spec.name not in HYPER_NAMES:
        desc.description += f" (read-only: {READ_ONLY_WHY.get(spec.name, 'read at start')})"
    elif built:
        desc.description += f" (read-only: {BUILT_WHY})"
    else:
        desc.read_only = False
        desc.description += (" (settable until the learner is built from the first "
                             "observation, read-only after)")
    return desc


class LearnerControl:
    """The runtime control of `LearnerNode` (a mixin: it uses the node's learner, streams and
    counters). `setup_control` creates the services, the parameter callbacks, the wait check
    and the diagnostics."""

    def setup_control(self) -> None:
        """Services, parameter callbacks, the wait for sims, diagnostics."""
        self.learning = True
        self.diverged: str | None = None  # what diverged and at which step
        self.watch: DivergenceWatch | None = None
        self._good_step = 0  # the step whose Theta passed the divergence check last
        self._internal_set = False  # the node itself sets parameters (no log, not 'given')
        self._deploy_rng = evaluation_rng(self.p["seed"])
        self._checkpoint_at: float | None = None
        self._step_rate = diagnostics.RateMeter(self.total_steps)
        self._act_rate = diagnostics.RateMeter()
        self.acted = 0  # observations acted on (learning or not)
        prefix = "~/"
        self.create_service(Trigger, prefix + "save_checkpoint", self._on_save_checkpoint)
        self.create_service(SetBool, prefix + "set_learning", self._on_set_learning)
        self.create_service(Trigger, prefix + "reset", self._on_reset)
        self._wrong_types: dict[str, str] = {}
        self.add_pre_set_parameters_callback(self._pass_wrong_types)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.create_timer(1.0, self._check_waiting)
        self.diagnostics = diagnostics.DiagnosticsPublisher(self, self._report)
        self.compiled = BackgroundSteps(self.p["compiled"], self._compiled_ready)

    # ----- the learner's policy ----------------------------------------------------------------

    @property
    def updating(self) -> bool:
        """The learner learns from the next step (learning on, no divergence)."""
        return self.learning and self.diverged is None

    def new_agent(self) -> Agent:
        """An Agent for one sim session: the learner, or its frozen greedy policy."""
        policy = self.learner if self.updating else FrozenPolicy(self.learner, self._deploy_rng)
        return Agent(policy, self.features)

    def attach_steps(self, agent: Agent) -> None:
        """Let a learning agent act and learn through the compiled steps once they are ready
        (the same numbers, so it may switch at any step)."""
        if agent.learner is self.learner:
            agent.steps = self.compiled.steps_for(self.learner)

    def _compiled_ready(self, seconds: float, problem: str | None) -> None:
        # called from the loading thread (the logger is thread-safe)
        if problem is None:
            self.get_logger().info(f"compiled learner steps ready ({seconds:.1f} s to load)")
        elif problem != "off":
            self.get_logger().info(f"learning on the Python path: {problem}")

    def _switch_agents(self) -> None:
        """Every session gets a new Agent (it joins its episode at its next observation)."""
        for stream in self.streams:
            for state in stream.acceptance.sessions.values():
                state.payload.agent = self.new_agent()

    def adopt_built(self, learner: Any) -> None:
        """After the learner is built (or rebuilt): show its hyper-parameters as the ROS
        parameters, lock the built ones and start watching it for divergence."""
        self.set_internally({k: v for k, v in learner.hyper.items() if self.has_parameter(k)})
        self.hyper = dict(learner.hyper)
        for name in learner.hyper:
            if name not in RUNTIME_PARAMS and self.has_parameter(name) and \
                    not self.describe_parameter(name).read_only:
                self.set_descriptor(name, describe(self.param_specs[name], built=True))
        self.watch = DivergenceWatch(learner.gamma, learner.n_features, learner.n_rejected)
        self.watch.check(learner)
        self._good_step = self.total_steps

    def set_internally(self, values: dict[str, Any]) -> None:
        """Set ROS parameters to the values in use (not logged, not counted as given)."""
        changed = [Parameter(k, value=v) for k, v in values.items()
                   if self.get_parameter(k).value != v]
        if not changed:
            return
        self._internal_set = True
        try:
            results = self.set_parameters(changed)
        finally:
            self._internal_set = False
        for param, result in zip(changed, results, strict=True):
            if not result.successful:
                self.get_logger().warning(f"parameter '{param.name}' cannot show the value "
                                          f"in use {param.value!r}: {result.reason}")

    # ----- parameters ------------------------------------------------------------------------

    def _pass_wrong_types(self, params: list[Parameter]) -> list[Parameter]:
        """A value of the wrong ROS type (`ros2 param set /learner epsilon 0`) would be refused
        by rclpy in its own words: note the node's refusal (as at start: 'write 0.0, not 0')
        and let the current value through in its place, for `_check_parameters` to refuse."""
        self._wrong_types = {}
        out = []
        for param in params:
            spec = self.param_specs.get(param.name)
            if spec is not None and param.type_ != Parameter.Type.NOT_SET and \
                    param.type_.value != descriptor(spec).type:
                self._wrong_types[param.name] = wrong_type(spec, param)
                param = self.get_parameter(param.name)
            out.append(param)
        return out

    def _check_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Refuse a value of the wrong type or one its ParamSpec refuses (the message names
        the parameter and its range), or one the built learner refuses."""
        for param in params:
            spec = self.param_specs.get(param.name)
            if spec is None:
                continue
            if param.name in self._wrong_types:
                return SetParametersResult(successful=False,
                                           reason=self._wrong_types[param.name])
            try:
                value = spec.validate(param.value)
                if param.name in self.hyper and self.agent_template is not None:
                    self.learner.checked_hyper(param.name, value)
            except ValueError as err:
                return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list[Parameter]) -> None:
        """Apply accepted values: the learner's hyper-parameters (`set_hyper`), the output
        periods; log each with its step (unless the node set it itself)."""
        for param in params:
            name = param.name
            spec = self.param_specs.get(name)
            if spec is None:
                continue
            value = spec.validate(param.value)
            old = self.hyper.get(name, self.p.get(name))
            if name in self.hyper:
                self.hyper[name] = value
                if name in RUNTIME_PARAMS and self.agent_template is not None:
                    self.learner.set_hyper(name, value)
            else:
                self.p[name] = value
                if name == "stats_rate_hz":
                    self._restart_stats_timer()
            if not self._internal_set:
                self.given.add(name)
                self.get_logger().info(f"parameter {name}: {old!r} -> {value!r} at step "
                                       f"{self.total_steps}")

    # ----- services ----------------------------------------------------------------------------

    def _on_save_checkpoint(self, _request: Any, response: Any) -> Any:
        if self.agent_template is None:
            response.success, response.message = False, "no learner yet (no observation)"
        elif not self.p["checkpoint"]:
            response.success = False
            response.message = "no checkpoint file: start the learner with -p checkpoint:=FILE"
        else:
            path = self._save()
            response.success = True
            response.message = f"checkpoint {path} at step {self.total_steps}"
            self.get_logger().info(f"save_checkpoint: {response.message}")
        return response

    def _on_set_learning(self, request: Any, response: Any) -> Any:
        wanted = bool(request.data)
        if wanted and self.diverged is not None:
            response.success = False
            response.message = (f"the learner diverged {self.diverged}; call ~/reset first "
                                "(after lowering the step size)")
            return response
        response.success = True
        if wanted == self.learning:
            response.message = f"already {'learning' if wanted else 'deployed'}"
            return response
        self.learning = wanted
        if not wanted:
            self._deploy_rng = evaluation_rng(self.p["seed"])
        if self.agent_template is not None:
            self._switch_agents()
        what = "learning" if wanted else "deploy (greedy, no updates, no exploration)"
        response.message = f"{what} from step {self.total_steps}"
        self.get_logger().info(f"set_learning {str(wanted).lower()}: {response.message}")
        return response

    def _on_reset(self, _request: Any, response: Any) -> Any:
        if self.agent_template is None:
            response.success, response.message = False, "no learner yet (no observation)"
            return response
        resume = self.p["resume_from"]
        if resume:
            learner = Agent.load(resume).learner
            for name in RUNTIME_PARAMS:
                if name in learner.hyper and learner.hyper[name] != self.hyper[name]:
                    learner.set_hyper(name, self.hyper[name])
        else:
            learner = make_learner(**self.learner.config())
        self._adopt(learner, self.features)
        self.adopt_built(learner)
        cleared = "" if self.diverged is None else " (divergence cleared)"
        self.diverged = None
        self._switch_agents()
        self._publish_omega()
        what = f"Theta and Omega of {resume}" if resume else "a fresh Theta and Omega"
        response.success = True
        response.message = f"{what} at step {self.total_steps}{cleared}"
        self.get_logger().info(f"reset: {response.message}")
        return response

    # ----- divergence --------------------------------------------------------------------------

    def check_divergence(self, rewards: np.ndarray, state: np.ndarray) -> None:
        """After an update: stop learning if the learner diverged (see `_diverge`)."""
        watch = self.watch
        # the bound is on what the learner learns from (summed, scaled): not the sim's rewards
        watch.saw_rewards(self.learner.learned_rewards(rewards))
        problem = watch.check(self.learner)
        if problem is None:
            self._good_step = self.total_steps
        else:
            self._diverge(problem, state)

    def _diverge(self, problem: str, state: np.ndarray) -> None:
        """Put the last good Theta back (and its Omega, Eq. 11), serve the greedy policy from
        now on, log one error with the likely cause."""
        learner = self.learner
        good = self.watch.good_theta
        good = np.zeros_like(learner.theta) if good is None else good
        omega = (om.omega_from_theta(good, learner.omega_eps, learner.omega_floor)
                 if learner.method == "mar" else None)
        learner.set_parameters(good, omega)
        self.diverged = f"at step {self.total_steps}: {problem}"
        self._deploy_rng = evaluation_rng(self.p["seed"])
        self._switch_agents()
        self._publish_omega()
        phi = self.features(np.asarray(state, float))
        name = self.get_fully_qualified_name()
        self.get_logger().error(
            f"the learner diverged at step {self.total_steps} ({problem}); likely cause: "
            f"{likely_cause(learner, phi)}. Updates stopped, Theta of step {self._good_step} "
            f"kept, commands go on with its greedy policy. To learn again: lower the step "
            f"size (ros2 param set {name} alpha ...), then ros2 service call {name}/reset "
            "std_srvs/srv/Trigger")

    # ----- waiting for sims --------------------------------------------------------------------

    def stream_topic(self, stream: Any) -> str:
        """The observation topic of `stream`, resolved (e.g. '/sim0/observation')."""
        return self.resolve_topic_name(stream.observation_topic)

    def _check_waiting(self) -> None:
        """Log 'waiting for a sim on NS (N s)' for a stream that has sent nothing (or nothing
        for a while): after WAIT_FIRST_LOG seconds, then at doubling intervals."""
        now = time.monotonic()
        for stream in self.streams:
            quiet = now - (stream.heard_at or self.started_at)
            if quiet < WAIT_FIRST_LOG:  # heard from lately: start over
                stream.wait_log_at = WAIT_FIRST_LOG
            elif quiet >= stream.wait_log_at:
                what = "nothing on" if stream.heard_at is None else "nothing new on"
                self.get_logger().info(
                    f"waiting for a sim on {self.stream_namespace(stream)} ({quiet:.0f} s): "
                    f"{what} {self.stream_topic(stream)}")
                stream.wait_log_at = min(2 * stream.wait_log_at,
                                         stream.wait_log_at + WAIT_MAX_INTERVAL)

    def stream_namespace(self, stream: Any) -> str:
        """The namespace of `stream` as the user sees it ('' is the node's own)."""
        return stream.namespace or self.get_namespace()

    def waiting_streams(self) -> list[tuple[Any, float]]:
        """The streams quiet for WAIT_FIRST_LOG seconds or more, with how long."""
        now = time.monotonic()
        out = []
        for stream in self.streams:
            quiet = now - (stream.heard_at or self.started_at)
            if quiet >= WAIT_FIRST_LOG:
                out.append((stream, quiet))
        return out

    # ----- diagnostics -------------------------------------------------------------------------

    def _report(self) -> diagnostics.Report:
        """The learner's diagnostics status (msg_docs/diagnostics.md)."""
        now = time.monotonic()
        rate = self._step_rate.rate(self.total_steps)
        age = None if self._checkpoint_at is None else now - self._checkpoint_at
        state = ("diverged" if self.diverged else "learning" if self.learning else "deploy")
        values: dict[str, Any] = {
            "state": state, "steps": self.total_steps, "steps per second": rate,
            "commands per second": self._act_rate.rate(self.acted),
            "episodes": self.total_episodes, "last return": self.last_return,
            "diverged": self.diverged or "no",
            "checkpoint": self.p["checkpoint"] or "(none)",
            "checkpoint age (s)": "never written" if age is None else age,
            "rejected": self.rejections.total,
            **{f"rejected {k}": v for k, v in sorted(self.rejections.counts.items())},
        }
        waiting = self.waiting_streams()
        for stream in self.streams:
            quiet = dict((id(s), q) for s, q in waiting).get(id(stream))
            values[f"sim {self.stream_namespace(stream)}"] = (
                f"{stream.steps} steps" if quiet is None else
                f"waiting {quiet:.0f} s (nothing on {self.stream_topic(stream)})")
        if self.diverged:
            return diagnostics.ERROR, (f"diverged {self.diverged}; updates stopped, commands "
                                       "go on"), values
        if waiting:
            stream, quiet = waiting[0]
            return diagnostics.WARN, (f"waiting for a sim on {self.stream_namespace(stream)} "
                                      f"({quiet:.0f} s)"), values
        if not self.learning:
            return diagnostics.OK, "deploy: greedy policy, no updates", values
        return diagnostics.OK, f"learning, {rate:.4g} steps/s", values
