"""`marl-ros --help` stays light: building every sub-command's parser and printing any help
imports none of numpy, scipy, rclpy and numba (they cost most of a second at start-up; each
command imports what it needs when it runs). Checked in a fresh interpreter on sys.modules, not
by timing. The parsers stay complete: their choices come from `marl_ros.names`, which must equal
the real lists."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from marl_ros import names

HEAVY = ("numpy", "scipy", "rclpy", "numba")

# In a fresh interpreter: build the parser, print the help of `marl-ros` and of every
# sub-command, then list what of HEAVY got imported and what the helps said.
PROBE = """
import contextlib, io, json, sys
import marl_ros.cli as cli
parser = cli.build_parser()
commands = list(parser._subparsers._group_actions[0].choices)
helps = {}
for argv in [["--help"]] + [[c, "--help"] for c in commands]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        cli.main(argv)
    helps[" ".join(argv)] = out.getvalue()
print(json.dumps({"loaded": [m for m in sys.argv[1:] if m in sys.modules],
                  "commands": commands, "helps": helps}))
"""


@pytest.fixture(scope="module")
def probe() -> dict:
    """What the fresh interpreter saw."""
    out = subprocess.run([sys.executable, "-c", PROBE, *HEAVY], capture_output=True, text=True,
                         check=True, timeout=120)
    return json.loads(out.stdout)


def test_help_imports_no_numpy_scipy_rclpy_or_numba(probe: dict) -> None:
    """Neither the parsers nor any help import the heavy packages."""
    assert probe["loaded"] == []
    assert len(probe["helps"]) == len(probe["commands"]) + 1


def test_the_parsers_are_complete(probe: dict) -> None:
    """Every sub-command is listed, and the choices appear in full in their helps."""
    top = probe["helps"]["--help"]
    for command in ("demo", "experiment", "reproduce", "record", "replay", "inspect",
                    "learn-offline", "evaluate", "plot", "launch"):
        assert command in probe["commands"]
        assert command in top
    experiment = " ".join(probe["helps"]["experiment --help"].split())
    assert "{" + ",".join(names.ALGOS) + "}" in experiment
    assert "{" + ",".join(names.METHODS) + "}" in experiment
    assert "{" + ",".join(names.DOMAIN_NAMES) + "}" in experiment
    assert "--max-chunk-age" in probe["helps"]["record --help"]
    assert "--wait-matching-subscriptions" in probe["helps"]["replay --help"]


def test_the_light_names_are_the_real_ones() -> None:
    """`marl_ros.names` lists exactly the learners, methods and domains that exist."""
    from marl_ros.core.learner_base import METHODS
    from marl_ros.core.learners import ALGOS
    from marl_ros.sims import DOMAIN_NAMES

    assert names.ALGOS == ALGOS, "update marl_ros/names.py: ALGOS"
    assert names.METHODS == METHODS, "update marl_ros/names.py: METHODS"
    assert names.DOMAIN_NAMES == DOMAIN_NAMES, "update marl_ros/names.py: DOMAIN_NAMES"
