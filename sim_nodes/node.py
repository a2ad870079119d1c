"""`python -m sim_nodes.node DOMAIN --ros-args ...`: the sim node executables of
`marl_ros.ros.sim_node`, under the name the domain spec uses (a facade, see sim_nodes/__init__)."""

import sys

from marl_ros.ros.sim_node import main, main_cli, main_gridworld, main_helicopter, main_pst

__all__ = ["main", "main_cli", "main_gridworld", "main_helicopter", "main_pst"]

if __name__ == "__main__":
    sys.exit(main_cli())
