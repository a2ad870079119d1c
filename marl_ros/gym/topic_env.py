"""Any simulator that follows msg_docs/, over DDS, as a Gymnasium environment, in lockstep.

    from marl_ros.gym import TopicEnv
    env = TopicEnv(namespace="/sim0")         # a small rclpy node in this process
    obs, info = env.reset(seed=7)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample(
        mask=info["action_mask"]))
    env.close()

The spaces come from the sim's `sim_info`: `MultiDiscrete(sub_action_sizes)` and a float64
`Box` of the state's length (with our domains' bounds when sim_info names one of our domains
with its parameters, unbounded otherwise); `gamma`, `episode_cap`, `sub_action_names` and
`state_labels` are attributes. The sim must run in lockstep mode and be commanded by this env
alone. The env drives the run of the first sim_info it hears (`env.run`): its commands carry
that run id, and another run's sim_info or observations on the same topics (a replay, a second
run) are ignored; a timeout names such a sim_info if one came (a sim restarted without
`run_id` draws a new run id: make a new TopicEnv).

`step` publishes the command for the current (session, episode, step) and spins the node until
the observation answering it arrives (re-sending the command every `resend_timeout` of the sim,
up to `timeout` seconds, then TimeoutError). The observation gives the state, the per-sub-action
rewards (`info["sub_action_rewards"]`; the reward is their sum, `math.fsum`: the topics carry no
other, so it may differ from a domain's single reward in the last bit), the terminal and
truncated flags (the sim's own cap), `info["action_mask"]` and `info["substituted"]`, as the
in-process `DomainEnv` gives them; `env.ids` is the sim's (session, episode, step) of the
current observation (not in `info`: Gymnasium wants equal infos for equal seeds and actions).

`reset(seed=s)` asks the sim to start a new episode with `reset(seed=s)` (the `reset` topic,
msg_docs/reset.md; sims that take it say `"accepts_reset": true` in sim_info); `reset()` takes
the sim's current episode if nothing was done in it yet (a fresh sim's first episode, seeded by
its `seed` parameter, or the episode the sim began after the last one ended), else asks for a
new episode that continues the sim's generator. So a run of `reset(seed=s)`, steps and `reset()`
gives the trajectory of the in-process env with the same seeds and actions. A sim without reset
requests can only be joined at an episode's start: a seed is then ignored (with a warning) and a
reset in the middle of an episode is refused. `env.np_random` is this process's generator (for
sampling), not the sim's.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
import rclpy
from gymnasium import spaces
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray, String

from marl_ros.gym.domain_env import (
    INFO_MASK,
    INFO_REWARDS,
    INFO_SUBSTITUTED,
    mask_info,
    observation_bounds,
)
from marl_ros.ros import messages, topics
from marl_ros.ros.records import MalformedMessage
from marl_ros.sims import DOMAINS, make_domain

DEFAULT_TIMEOUT = 10.0
#: observations kept per env (a lockstep sim sends one per step; older ones are of no use)
MAX_KEPT = 64
_NODE_IDS = itertools.count()


class TopicEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """A lockstep sim on the ROS graph as a Gymnasium env (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, namespace: str = "", *, timeout: float = DEFAULT_TIMEOUT,
                 domain_id: int | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (use None)")
        if not (isinstance(timeout, int | float) and math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        self.render_mode = None
        self.namespace = namespace
        self.timeout = float(timeout)
        self._context = rclpy.Context()
        rclpy.init(context=self._context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self._node = rclpy.create_node(f"topic_env_{os.getpid()}_{next(_NODE_IDS)}",
                                       context=self._context)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._closed = False
        self._info: dict[str, Any] | None = None
        self._seen: dict[tuple[int, int], messages.Observation] = {}
        self._newest: messages.Observation | None = None
        self._current: messages.Observation | None = None  # the step we are at
        self._session: int | None = None  # the sim start this env drives
        #: the run of the sim (its sim_info's `run`; None: a sim of before run ids)
        self.run: int | None = None
        self._other_info: dict[str, Any] | None = None  # the last sim_info of another run
        self._stepped_episode: int | None = None  # the last episode this env acted in
        self._warned_seed = False
        node = self._node
        node.create_subscription(String, topics.namespaced(namespace, topics.SIM_INFO),
                                 self._on_info, topics.INFO_READER_QOS)
        node.create_subscription(Float64MultiArray,
                                 topics.namespaced(namespace, topics.OBSERVATION),
                                 self._on_observation, topics.STEP_QOS)
        self._cmd_pub = node.create_publisher(
            Float64MultiArray, topics.namespaced(namespace, topics.COMMAND), topics.STEP_QOS)
        self._reset_pub = node.create_publisher(
            Float64MultiArray, topics.namespaced(namespace, topics.RESET), topics.STEP_QOS)
        try:
            self._setup(self._wait(lambda: self._info, "sim_info"))
        except BaseException:
            self.close()
            raise

    # ----- set-up from sim_info ----------------------------------------------------------------

    def _setup(self, info: dict[str, Any]) -> None:
        if info.get("mode", "lockstep") != "lockstep":
            raise ValueError(f"the sim at {self._where} runs in {info['mode']!r} mode; "
                             "TopicEnv needs lockstep (-p mode:=lockstep)")
        self.sim_info = info
        self.gamma = float(info["gamma"])
        self.episode_cap = int(info["episode_cap"])
        self.sub_action_names = tuple(str(n) for n in info["sub_action_names"])
        self.sub_action_sizes = tuple(int(s) for s in info["sub_action_sizes"])
        self.state_labels = tuple(str(s) for s in info["state_labels"])
        self.resend_timeout = float(info.get("resend_timeout", 0.5))
        self.accepts_reset = info.get("accepts_reset") is True
        self._session = int(info["session"])
        self.run = None if info.get("run") is None else int(info["run"])
        self._encoder = messages.CommandEncoder(self.sub_action_names, self.run)  # echoes it
        self.action_space = spaces.MultiDiscrete(np.array(self.sub_action_sizes,
                                                          dtype=np.int64))
        low, high = self._bounds(info)
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self._wait(lambda: self._cmd_pub.get_subscription_count() > 0,
                   "command subscriber")
        if self.accepts_reset:
            self._wait(lambda: self._reset_pub.get_subscription_count() > 0,
                       "reset subscriber")

    def _bounds(self, info: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Our domain's bounds when sim_info describes it exactly, else unbounded."""
        dim = len(self.state_labels)
        unbounded = (np.full(dim, -np.inf), np.full(dim, np.inf))
        if info["domain"] not in DOMAINS or not isinstance(info.get("params"), dict):
            return unbounded
        try:
            domain = make_domain(info["domain"], **info["params"])
        except ValueError:
            return unbounded
        if (domain.state_labels, domain.sub_action_sizes) != (self.state_labels,
                                                              self.sub_action_sizes):
            return unbounded
        return observation_bounds(domain)

    @property
    def _where(self) -> str:
        return self.namespace or "the node's namespace"

    # ----- callbacks ---------------------------------------------------------------------------

    def _on_info(self, msg: String) -> None:
        try:
            info = messages.decode_sim_info(msg)
        except MalformedMessage:
            return  # not a sim_info: the previous one stays
        if self.run is not None and info.get("run") != self.run:
            # another run's (a replay, a second run on these topics): never this sim's; kept
            # to name it if this sim stops answering (a sim restarted without run_id)
            self._other_info = info
            return
        self._info = info

    def _on_observation(self, msg: Float64MultiArray) -> None:
        if self._info is None:
            return
        try:
            obs = messages.decode_observation(msg)
        except MalformedMessage:
            return
        if obs.session != self._session or obs.run != self.run:
            return  # another start of the sim, or another run's
        if len(self._seen) >= MAX_KEPT:
            self._seen.pop(next(iter(self._seen)))
        self._seen[(obs.episode, obs.step)] = obs
        if self._newest is None or (obs.episode, obs.step) > (self._newest.episode,
                                                              self._newest.step):
            self._newest = obs

    # ----- waiting ----------------------------------------------------------------------------

    def _wait(self, condition: Callable[[], Any], what: str,
              every: Callable[[], None] | None = None) -> Any:
        """Spin the node until `condition()` is truthy; `every` runs at each re-send period.
        TimeoutError after `timeout` seconds."""
        start = time.monotonic()
        deadline = start + self.timeout
        resend_at = start + getattr(self, "resend_timeout", 0.5)
        while True:
            value = condition()
            if value:
                return value
            now = time.monotonic()
            if now > deadline:
                other = self._other_info
                if other is not None:
                    raise TimeoutError(
                        f"TopicEnv: no {what} from the sim at {self._where} (run {self.run}) "
                        f"within {self.timeout:g} s; a sim of run {other.get('run')} (session "
                        f"{other.get('session')}) announced itself there meanwhile: this sim "
                        "restarted without run_id (make a new TopicEnv), or another run shares "
                        "its topics")
                raise TimeoutError(f"TopicEnv: no {what} from the sim at {self._where} within "
                                   f"{self.timeout:g} s (is it running, in lockstep, on this "
                                   "ROS_DOMAIN_ID?)")
            if every is not None and now >= resend_at:
                every()
                resend_at = now + self.resend_timeout
            self._executor.spin_once(timeout_sec=0.005)

    def _observation(self, episode: int, step: int, what: str,
                     send: Callable[[], None] | None = None) -> messages.Observation:
        """The observation (episode, step) of the sim's session, sending `send` until it
        comes."""
        if send is not None:
            send()

        def arrived() -> messages.Observation | None:
            if int(self._info["session"]) != self._session:
                raise RuntimeError(f"the sim at {self._where} restarted (session "
                                   f"{self._session} -> {self._info['session']}); make a new "
                                   "TopicEnv")
            return self._seen.get((episode, step))

        return self._wait(arrived, what, send)

    # ----- Gymnasium API -----------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode of the sim (see the module docstring); `options` is unused."""
        super().reset(seed=seed)
        newest = self._wait(lambda: self._newest, "observation")
        episode = newest.episode
        if newest.done:  # the sim starts the next episode at once
            episode += 1
            self._observation(episode, 0, f"start of episode {episode}")
        start = self._seen.get((episode, 0))
        untouched = self._newest is start and self._stepped_episode != episode
        if seed is None and untouched:
            return self._begin(start)
        if not self.accepts_reset:
            if not untouched:
                raise RuntimeError(f"the sim at {self._where} does not take reset requests "
                                   "(its sim_info lacks 'accepts_reset'): reset() works there "
                                   "only at the start of an episode")
            if not self._warned_seed:
                self._warned_seed = True
                gymnasium.logger.warn(f"the sim at {self._where} cannot be re-seeded; seed "
                                      f"{seed} ignored (seed it with its 'seed' parameter)")
            return self._begin(start)
        request = messages.encode_reset(self._session, episode, seed)
        answer = self._observation(episode + 1, 0, f"answer to a reset of episode {episode}",
                                   lambda: self._reset_pub.publish(request))
        return self._begin(answer)

    def _begin(self, obs: messages.Observation) -> tuple[np.ndarray, dict[str, Any]]:
        self._current = obs
        self._drop_before(obs)
        return obs.state.copy(), {INFO_MASK: mask_info(obs.masks)}

    def _drop_before(self, obs: messages.Observation) -> None:
        for key in [k for k in self._seen if k < (obs.episode, obs.step)]:
            del self._seen[key]

    def step(
        self, action: Sequence[int] | np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Send one composite action and wait for the observation that answers it."""
        current = self._current
        if current is None or current.done:
            raise RuntimeError("TopicEnv: call reset() before step()" if current is None else
                               "TopicEnv: the episode ended; call reset() before step()")
        indices = self._check(action)
        episode, step = current.episode, current.step
        command = self._encoder.encode(self._session, episode, step, indices)
        self._stepped_episode = episode
        obs = self._observation(episode, step + 1, f"answer to step {step} of episode "
                                f"{episode}", lambda: self._cmd_pub.publish(command))
        self._current = obs
        self._drop_before(obs)
        info = {
            INFO_MASK: mask_info(obs.masks),
            INFO_REWARDS: obs.rewards.copy(),
            INFO_SUBSTITUTED: np.asarray(obs.substituted, dtype=np.int8),
        }
        return (obs.state.copy(), math.fsum(obs.rewards.tolist()), bool(obs.terminal),
                bool(obs.truncated), info)

    @property
    def ids(self) -> tuple[int, int, int] | None:
        """(session, episode, step) of the current observation (None before the first
        reset)."""
        return None if self._current is None else self._current.key

    def _check(self, action: Sequence[int] | np.ndarray) -> list[int]:
        """The action as one int per sub-action; ValueError naming a bad one."""
        values = np.asarray(action)
        if values.shape != (len(self.sub_action_sizes),):
            raise ValueError(f"expected {len(self.sub_action_sizes)} sub-action indices "
                             f"({', '.join(self.sub_action_names)}), got {action!r}")
        out = []
        for i, (value, size) in enumerate(zip(values.tolist(), self.sub_action_sizes,
                                              strict=True)):
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < size:
                raise ValueError(f"sub-action {i} '{self.sub_action_names[i]}' needs an "
                                 f"integer index in 0..{size - 1}, got {value!r}")
            out.append(value)
        return out

    def close(self) -> None:
        """Destroy the node and its ROS context (safe to call twice)."""
        if self._closed:
            return
        self._closed = True
        self._executor.shutdown()
        self._node.destroy_node()
        rclpy.try_shutdown(context=self._context)
