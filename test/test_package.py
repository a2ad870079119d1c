"""The ROS 2 package itself: package.xml is valid for catkin_pkg, colcon identifies and builds it,
and the build installs every executable where `ros2 run` looks for it."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from catkin_pkg.package import parse_package
from conftest import REPO_ROOT

EXECUTABLES = ("gridworld_sim", "pst_sim", "helicopter_sim", "learner", "recorder", "replay")


def test_package_xml_is_valid_format_3_ament_python():
    package = parse_package(REPO_ROOT / "package.xml")  # raises on an invalid manifest
    package.validate()
    assert package.package_format == 3
    assert package.name == "marl_ros"
    assert package.get_build_type() == "ament_python"
    assert all("@" in m.email and not m.email.endswith(".example") for m in package.maintainers)
    run_keys = {d.name for d in package.exec_depends}
    assert {"rclpy", "std_msgs", "geometry_msgs", "rcl_interfaces", "python3-numpy",
            "python3-scipy"} <= run_keys


def test_package_xml_declares_exactly_the_ros_packages_the_code_imports():
    """Every ROS package imported (one this environment's ament index has a package.xml for) is
    an exec_depend, and every ROS exec_depend is imported."""
    imported = set()
    for path in [*(REPO_ROOT / "marl_ros").rglob("*.py"), *(REPO_ROOT / "sim_nodes").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                imported |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                imported.add(node.module.split(".")[0])
    share = Path(sys.prefix) / "share"
    ros_imports = {name for name in imported - {"marl_ros", "sim_nodes"}
                   if (share / name / "package.xml").is_file()}
    assert {"rclpy", "rcl_interfaces"} <= ros_imports  # the check sees the ROS imports
    ros_keys = {d.name for d in parse_package(REPO_ROOT / "package.xml").exec_depends
                if not d.name.startswith("python3-")}
    assert ros_keys == ros_imports


def test_colcon_identifies_the_package_as_ament_python(tmp_path):
    colcon = Path(sys.executable).parent / "colcon"
    out = subprocess.run(
        [str(colcon), "list", "--base-paths", str(REPO_ROOT)],
        cwd=tmp_path,  # colcon writes its log/ folder into the working directory
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert (tmp_path / "log").is_dir()  # not in the repository
    name, _path, build_type = out.split()[:3]
    assert (name, build_type) == ("marl_ros", "(ros.ament_python)")


def test_colcon_build_installs_every_executable(colcon_install):
    for exe in EXECUTABLES + ("marl-ros",):
        path = colcon_install.executable(exe)
        assert path.is_file(), f"{exe} not installed under lib/marl_ros"
    share = colcon_install.prefix / "share"
    assert (share / "marl_ros" / "package.xml").is_file()
    assert (share / "ament_index" / "resource_index" / "packages" / "marl_ros").is_file()
    assert "marl_ros" in colcon_install.env.get("AMENT_PREFIX_PATH", "")


def test_installed_cli_runs_from_the_install(colcon_install):
    result = subprocess.run(
        [str(colcon_install.executable("marl-ros")), "--help"],
        env=colcon_install.env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert "marl-ros" in result.stdout
