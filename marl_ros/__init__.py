"""marl_ros: multi-action reinforcement learning with a learned relationship between sub-actions.

The math (features, Omega, learners) lives in modules that never import ROS; the ROS nodes are
thin adapters around them. See docs/architecture.md for the map of the house.
"""

__version__ = "0.1.0"
