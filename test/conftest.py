"""Shared fixtures. ROS tests get their own ROS_DOMAIN_ID (localhost discovery only) through
`ros_env`, so runs on one machine never see each other's nodes."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from ros2_cli_helpers import ros2_tools_missing

from marl_ros.ros.procs import DomainLease

REPO_ROOT = Path(__file__).resolve().parents[1]

# Fast DDS's writer heartbeats every 0.1 s and participant announcements every 0.25 s instead of
# 3 s, for every process the tests start (they inherit this environment) and for the tests' own
# nodes: a node's first message no longer waits for a heartbeat (the profile file says why).
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE",
                      str(Path(__file__).with_name("fastdds_quick_discovery.xml")))

# The ros2 command-line tests need the official tools (../shared/ros2-tools or already in the
# venv). Without them they are not collected, and the summary says so: a test that fails or
# skips would turn every run without that folder red or hide the gap among the skips.
ROS2_TOOLS_MISSING = ros2_tools_missing()
collect_ignore = ["test_ros2_cli.py"] if ROS2_TOOLS_MISSING else []


# The longest files (about 50-95 s each on 2 cores), handed out first: `make test`'s workers
# take whole files in collection order, and these, late in the alphabet, made a long tail.
LONGEST_FIRST = (
    "test_recording_launch.py", "test_reproduce.py", "test_ros2_cli.py", "test_launch_signals.py",
    "test_recording_offline.py", "test_ros_control.py", "test_fast.py", "test_joint.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The files of LONGEST_FIRST first (in that order; the rest as collected). Named on the
    command line, test_ros2_cli.py is collected all the same: leave its tests out then too
    (the summary says why)."""
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole
    if ROS2_TOOLS_MISSING:
        left_out = [item for item in items if item.path.name == "test_ros2_cli.py"]
        if left_out:
            config.hook.pytest_deselected(items=left_out)
            items[:] = [item for item in items if item not in left_out]


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """Say in the summary when the ros2 command-line tests did not run, and why."""
    if ROS2_TOOLS_MISSING:
        terminalreporter.write_sep("=", "ros2 command-line tests not run", yellow=True)
        terminalreporter.write_line(ROS2_TOOLS_MISSING)


@pytest.fixture
def ros_env() -> Iterator[dict[str, str]]:
    """Environment for child processes on a private, localhost-only ROS graph."""
    with DomainLease() as lease:
        yield lease.env


class ColconInstall:
    """A colcon workspace holding a built copy of this package."""

    def __init__(self, workspace: Path) -> None:
        self.workspace = workspace
        self.prefix = workspace / "install" / "marl_ros"
        self.env = _sourced_env(workspace / "install" / "setup.sh")

    def executable(self, name: str) -> Path:
        """What `ros2 run marl_ros <name>` would start."""
        return self.prefix / "lib" / "marl_ros" / name


def _sourced_env(setup_script: Path) -> dict[str, str]:
    out = subprocess.run(
        ["sh", "-c", f'. "{setup_script}" && env -0'],
        check=True,
        capture_output=True,
        env=_venv_env(),
    ).stdout.decode()
    return dict(item.split("=", 1) for item in out.split("\0") if "=" in item)


def _venv_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


_NOT_SOURCES = shutil.ignore_patterns(
    ".venv", ".git", "build", "install", "log", "__pycache__", "*.egg-info", ".*_cache", "runs"
)


@pytest.fixture(scope="session")
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> ColconInstall:
    """`colcon build` of a copy of this package in a fresh workspace, once per test session."""
    workspace = tmp_path_factory.mktemp("colcon_ws")
    shutil.copytree(REPO_ROOT, workspace / "src" / "marl_ros", ignore=_NOT_SOURCES)
    result = subprocess.run(
        [str(Path(sys.executable).parent / "colcon"), "build"],
        cwd=workspace,
        env=_venv_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, f"colcon build failed:\n{result.stdout}\n{result.stderr}"
    from ros_helpers import marl_ros_cli

    # the per-step kernels its learners load: the cache is one for every copy of the same
    # sources (marl_ros.core.fast.cache), so the venv's compile serves the install's
    compiled = marl_ros_cli("compile", env=_venv_env(), timeout=600)
    assert compiled.returncode == 0, compiled.stdout + compiled.stderr
    return ColconInstall(workspace)


@pytest.fixture
def nodes(ros_env: dict[str, str], tmp_path: Path):
    """Start ROS nodes as child processes on the private graph; all are stopped at the end."""
    from ros_helpers import node_processes

    yield from node_processes(ros_env, tmp_path)


@pytest.fixture
def probe(ros_env: dict[str, str]):
    """An rclpy node in the test process, on the private graph, for publishing and listening."""
    from ros_helpers import probe_node

    yield from probe_node(ros_env)


@pytest.fixture(scope="session")
def ros2_tools() -> Path:
    """The official `ros2` command in this venv (installed from ../shared/ros2-tools once)."""
    from ros2_cli_helpers import install_ros2_tools

    return install_ros2_tools()


@pytest.fixture
def ros2(ros2_tools: Path, colcon_install: ColconInstall, ros_env: dict[str, str],
         tmp_path: Path):
    """`ros2` as a user runs it after `. install/setup.bash` (AMENT_PREFIX_PATH extended by
    the venv, README), on the test's private graph; everything it starts is stopped."""
    from ros2_cli_helpers import Ros2

    env = dict(colcon_install.env)
    env.update({k: ros_env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    env["AMENT_PREFIX_PATH"] = f"{env.get('AMENT_PREFIX_PATH', '')}{os.pathsep}{sys.prefix}"
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["PYTHONUNBUFFERED"] = "1"
    cli = Ros2(env, tmp_path)
    try:
        yield cli
    finally:
        cli.close()
