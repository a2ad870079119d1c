"""`sim_nodes`: the simulators' public name of `shared/specs/domains.md`, kept as a thin facade.

    from sim_nodes import make_domain
    env = make_domain("helicopter", noise_level=0.0)

The simulators live in `marl_ros.sims` (pure Python, no ROS) and their nodes in
`marl_ros.ros.sim_node`; this package only re-exports them, so that the spec's import and
`python -m sim_nodes.node pst` keep working (see docs/architecture.md, "Why sim_nodes is a
facade").
"""

from marl_ros.sims import *  # noqa: F403 - the facade re-exports exactly marl_ros.sims
from marl_ros.sims import __all__  # noqa: F401
