"""Gymnasium and PettingZoo adapters (the outermost layer, beside the CLI).

    import gymnasium
    import marl_ros.gym                      # registers the ids below (Gymnasium 1.x has no
    env = gymnasium.make("marl_ros/PST-v0")  # plugin entry points; or make("marl_ros.gym:...")

- `marl_ros/GridWorld-v0`, `marl_ros/PST-v0`, `marl_ros/Helicopter-v0`: `DomainEnv`, our
  domains with their parameters as make kwargs (see `marl_ros.gym.domain_env`);
- `PSTParallelEnv` / `pst_parallel_env(...)`: PST as a PettingZoo ParallelEnv, one agent per
  UAV (`marl_ros.gym.pst_parallel`);
- `TopicEnv(namespace=...)` (or `gymnasium.make("marl_ros/Topic-v0", namespace=...)`): any sim
  that follows msg_docs/, over DDS, as a Gymnasium env (`marl_ros.gym.topic_env`).

Importing this package loads neither rclpy nor pettingzoo: `TopicEnv` and the PettingZoo env are
imported on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium

from marl_ros.gym.domain_env import DomainEnv

NAMESPACE = "marl_ros"
#: Gymnasium id -> marl_ros domain name
GYM_IDS: dict[str, str] = {
    f"{NAMESPACE}/GridWorld-v0": "gridworld",
    f"{NAMESPACE}/PST-v0": "pst",
    f"{NAMESPACE}/Helicopter-v0": "helicopter",
}

for _gym_id, _domain in GYM_IDS.items():
    if _gym_id not in gymnasium.registry:
        gymnasium.register(_gym_id, entry_point="marl_ros.gym.domain_env:DomainEnv",
                           kwargs={"domain": _domain})

#: a sim on the ROS graph; `make` kwargs: namespace, timeout, domain_id
TOPIC_ID = f"{NAMESPACE}/Topic-v0"
if TOPIC_ID not in gymnasium.registry:
    gymnasium.register(TOPIC_ID, entry_point="marl_ros.gym.topic_env:TopicEnv")

_LAZY = {
    "TopicEnv": "marl_ros.gym.topic_env",
    "PSTParallelEnv": "marl_ros.gym.pst_parallel",
    "pst_parallel_env": "marl_ros.gym.pst_parallel",
}


def __getattr__(name: str) -> Any:
    """`TopicEnv` (rclpy) and the PettingZoo env (pettingzoo) load when first asked for."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'marl_ros.gym' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = ["GYM_IDS", "NAMESPACE", "TOPIC_ID", "DomainEnv", "PSTParallelEnv", "TopicEnv",
           "pst_parallel_env"]
