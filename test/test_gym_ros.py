"""TopicEnv against real sim nodes over DDS (each test on its own ROS_DOMAIN_ID, localhost
discovery): Gymnasium's checker, the same trajectory as the in-process env for the same seeds
and actions (resets by request, mid-episode too, and the sim's own episode ends), and what the
sim does with reset requests that are not for it."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from ros_helpers import node_processes, start_sim

import marl_ros.gym  # noqa: F401 - registers marl_ros/Topic-v0
from marl_ros.gym import DomainEnv, TopicEnv
from marl_ros.ros import messages, topics
from marl_ros.ros.contract import Float64MultiArray, String

NO_SPEC = "not having a spec"


@pytest.fixture
def nodes(ros_env, tmp_path):
    yield from node_processes(ros_env, tmp_path)


@pytest.fixture
def topic_env(ros_env, monkeypatch):
    """Make TopicEnvs on the test's graph (closed at the end)."""
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("ROS_LOCALHOST_ONLY", raising=False)
    made: list[TopicEnv] = []

    def make(namespace: str, **kwargs) -> TopicEnv:
        env = TopicEnv(namespace, domain_id=int(ros_env["ROS_DOMAIN_ID"]),
                       timeout=kwargs.pop("timeout", 20.0), **kwargs)
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()


def test_check_env_passes_against_a_live_sim(nodes, topic_env, ros_env, monkeypatch):
    start_sim(nodes, "pst", "seed:=3", namespace="/gym_check")
    env = topic_env("/gym_check")
    assert env.accepts_reset and env.sub_action_names == ("uav1", "uav2", "uav3")
    assert (env.gamma, env.episode_cap) == (0.9, 1000)
    assert env.observation_space == DomainEnv("pst").observation_space  # sim_info names pst
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [w for w in caught if NO_SPEC not in str(w.message)] == []
    # through gymnasium.make: the checker also makes a second env from the spec and closes it
    made = gymnasium.make("marl_ros/Topic-v0", namespace="/gym_check",
                          domain_id=int(ros_env["ROS_DOMAIN_ID"]), timeout=20.0)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(made.unwrapped)
        assert [str(w.message) for w in caught] == []
    finally:
        made.close()


def play(env: gymnasium.Env, script: list[tuple[int | None, int | None]],
         sizes: tuple[int, ...]) -> list[tuple]:
    """Run `script`: per episode (reset seed, steps or None = until it ends, at most 1000);
    actions from a fixed generator (illegal ones too; loitering everywhere when sizes are
    PST's and the steps are 'cap'). Returns every (obs, reward, terminated, truncated, info)."""
    rng = np.random.default_rng(17)
    out = []
    for seed, steps in script:
        obs, info = env.reset(seed=seed)
        out.append((obs, info))
        for _ in range(steps or 1000):
            action = np.ones(len(sizes), dtype=np.int64) if steps == 1000 else \
                rng.integers(sizes)
            result = env.step(action)
            out.append(result)
            if result[2] or result[3]:
                break
    return out


def assert_same_trajectory(over_dds: list[tuple], in_process: list[tuple]) -> None:
    assert len(over_dds) == len(in_process)
    for a, b in zip(over_dds, in_process, strict=True):
        assert np.array_equal(a[0], b[0]) and a[0].dtype == b[0].dtype
        info_a, info_b = a[-1], b[-1]
        assert [m.tolist() for m in info_a["action_mask"]] == \
            [m.tolist() for m in info_b["action_mask"]]
        if len(a) == 2:
            continue
        assert (a[2], a[3]) == (b[2], b[3])
        assert np.array_equal(info_a["sub_action_rewards"], info_b["sub_action_rewards"])
        assert np.array_equal(info_a["substituted"], info_b["substituted"])
        # the topics carry the per-sub-action rewards only: their sum (fsum) is the reward
        assert a[1] == pytest.approx(b[1], rel=1e-15, abs=1e-12)


@pytest.mark.parametrize("domain, params, script", [
    # seeded start, played to a crash; reset() continues; a seeded reset in mid-episode; the cap
    ("pst", (), [(5, None), (None, None), (None, 12), (9, None), (2, 1000)]),
    ("gridworld", ("noise:=0.3",), [(4, 40), (None, 30), (4, 40), (None, None)]),
])
def test_topic_env_gives_the_in_process_trajectory(nodes, topic_env, domain, params, script):
    start_sim(nodes, domain, "seed:=77", *params, namespace=f"/gym_{domain}")
    env = topic_env(f"/gym_{domain}")
    kwargs = {p.split(":=")[0]: float(p.split(":=")[1]) for p in params}
    reference = DomainEnv(domain, **kwargs)
    over_dds = play(env, script, env.sub_action_sizes)
    in_process = play(reference, script, reference.domain.sub_action_sizes)
    assert_same_trajectory(over_dds, in_process)
    flags = [r[2:4] for r in over_dds if len(r) == 5]
    if domain == "pst":
        assert flags.count((True, False)) >= 3 and flags[-1] == (False, True)
        assert sum(int(r[-1]["substituted"].sum()) for r in over_dds if len(r) == 5) > 0
    # after an episode's end, reset() takes the episode the sim began (no request), and takes
    # it again while nobody acted in it
    session, episode, _ = env.ids
    env.reset()
    assert env.ids == (session, episode + 1, 0)
    env.reset()
    assert env.ids == (session, episode + 1, 0)


def test_sim_ignores_reset_requests_not_for_it(nodes, topic_env):
    sim = start_sim(nodes, "pst", "seed:=1", namespace="/gym_bad")
    env = topic_env("/gym_bad")
    env.reset(seed=3)
    session, episode, _ = env.ids
    env.step([1, 1, 1])
    for request in (messages.encode_reset(session + 1, episode, 7),  # another sim's session
                    messages.encode_reset(session, episode + 5, 7),  # an episode not begun
                    messages.encode_reset(session, episode - 1, 7)):  # an old one, re-sent
        env._reset_pub.publish(request)
    bad = messages.encode_reset(session, episode, None)
    bad.data[2] = -2.0  # not a seed
    env._reset_pub.publish(bad)
    env.step([1, 1, 1])  # lockstep goes on in the same episode
    assert env.ids == (session, episode, 2)
    nodes.stop_all()
    log = nodes.log(sim)
    assert ("rejected commands: session: 1, unknown-step: 1, value: 1; ignored repeats "
            "(harmless): duplicate: 1") in log, log


def test_topic_env_ignores_another_runs_messages(nodes, topic_env):
    """Another run's sim_info (a replay, a second run on these topics) and a forged next
    observation of the env's session under another run id are ignored: the step gets the
    sim's own answer (the in-process trajectory), and the env's commands carry its sim's run
    id, which the sim takes."""
    start_sim(nodes, "gridworld", "seed:=5", namespace="/gym_runs")
    env = topic_env("/gym_runs")
    env.reset(seed=2)
    session, episode, step = env.ids
    assert env.run == env.sim_info["run"] and env._encoder.run == env.run
    other_run = env.run % (2**53 - 2) + 1
    node = env._node
    info_pub = node.create_publisher(String, "/gym_runs/sim_info", topics.LATCHED_QOS)
    obs_pub = node.create_publisher(Float64MultiArray, "/gym_runs/observation", topics.STEP_QOS)
    info_pub.publish(messages.encode_sim_info(dict(env.sim_info, run=other_run,
                                                   session=session + 1)))
    spec = messages.ObservationSpec(env.state_labels, env.sub_action_names, env.sub_action_sizes)
    forged = messages.ObservationEncoder(spec, other_run).encode(
        session, episode, step + 1, True, False, np.array([5.0, 8.0]), np.array([1.0, 1.0]),
        [np.ones(3, bool), np.ones(3, bool)])
    env._wait(lambda: env._other_info, "sim_info of the other run")  # heard, and set aside
    obs_pub.publish(forged)
    reference = DomainEnv("gridworld")
    reference.reset(seed=2)
    assert_same_trajectory([env.step([1, 1])], [reference.step([1, 1])])
    assert env.ids == (session, episode, step + 1) and env.sim_info["session"] == session
    env.step([1, 1])  # and the lockstep goes on


def test_topic_env_refuses_what_it_cannot_drive(nodes, topic_env):
    with pytest.raises(TimeoutError, match="no sim_info from the sim at /nobody within 1 s"):
        topic_env("/nobody", timeout=1.0)
    start_sim(nodes, "gridworld", "mode:=realtime", namespace="/gym_rt")
    with pytest.raises(ValueError, match="runs in 'realtime' mode; TopicEnv needs lockstep"):
        topic_env("/gym_rt")
    start_sim(nodes, "gridworld", namespace="/gym_ok")
    env = topic_env("/gym_ok")
    with pytest.raises(RuntimeError, match="call reset"):
        env.step([1, 1])
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"sub-action 1 'horizontal' needs an integer index in "
                                         r"0\.\.2, got 3"):
        env.step([1, 3])
