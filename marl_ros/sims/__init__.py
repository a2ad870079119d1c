"""The simulated domains (pure Python and numpy, no ROS); their nodes: `marl_ros.ros.sim_node`.

    from marl_ros.sims import make_domain
    env = make_domain("helicopter", noise_level=0.0)
    state = env.reset(seed=7)
    result = env.step([1, 2, 2])
"""

from __future__ import annotations

from typing import Any

from marl_ros.sims.domain import DEFAULT_SEED, Domain, Parameter, StepResult, Substitution
from marl_ros.sims.gridworld import GridWorld
from marl_ros.sims.helicopter import Helicopter
from marl_ros.sims.pst import PST

DOMAINS: dict[str, type[Domain]] = {cls.name: cls for cls in (GridWorld, PST, Helicopter)}
DOMAIN_NAMES: tuple[str, ...] = tuple(DOMAINS)


def make_domain(name: str, **params: Any) -> Domain:
    """A new domain by name ("gridworld", "pst", "helicopter") with keyword parameters.
    Unknown names, unknown parameters and out-of-range values raise ValueError saying what is
    valid."""
    cls = DOMAINS.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ValueError(f"unknown domain {name!r}; valid domains: {', '.join(DOMAIN_NAMES)}")
    return cls(**cls.validate_params(params))


__all__ = [
    "DEFAULT_SEED",
    "DOMAINS",
    "DOMAIN_NAMES",
    "Domain",
    "GridWorld",
    "Helicopter",
    "PST",
    "Parameter",
    "StepResult",
    "Substitution",
    "make_domain",
]
