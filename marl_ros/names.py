"""The names the command line offers as choices, importable without what they name.

`marl-ros --help` builds every sub-command's parser; importing the learners (scipy), the
domains (numpy) or the nodes (rclpy) for their names would cost most of a second, so the parsers
take the names from here. test/test_cli_startup.py checks that they equal the real ones
(`marl_ros.core.learners.ALGOS` and `METHODS`, `marl_ros.sims.DOMAIN_NAMES`): a learner, method
or domain added there must be added here too.
"""

from __future__ import annotations

ALGOS: tuple[str, ...] = ("gtd", "gq", "lspi", "lstdq")
METHODS: tuple[str, ...] = ("mar", "independent", "plain", "joint")
DOMAIN_NAMES: tuple[str, ...] = ("gridworld", "pst", "helicopter")
