"""The launch files and README's parameter file, without the ros2 tools (test_ros2_cli.py
runs them with `ros2 launch` and `ros2 run`): `colcon build` installs the launch files where
`ros2 launch marl_ros FILE` looks, the XML files are well formed, train.launch.py and
train.launch.xml take the same arguments with the same defaults, and README's
helicopter.params.yaml holds the helicopter config's learner values."""

from __future__ import annotations

import ast
import xml.etree.ElementTree as ET

import yaml
from conftest import REPO_ROOT
from ros2_cli_helpers import readme_params_file

from marl_ros.experiments.config import default_config

LAUNCH = REPO_ROOT / "launch"
FILES = ("train.launch.py", "train.launch.xml", "sim.launch.xml", "no_params.yaml")


def python_arguments() -> dict[str, str]:
    """train.launch.py's ARGUMENTS (name -> default), read without importing `launch`."""
    tree = ast.parse((LAUNCH / "train.launch.py").read_text())
    table = next(node.value for node in tree.body if isinstance(node, ast.Assign)
                 and any(getattr(t, "id", None) == "ARGUMENTS" for t in node.targets))
    return {name: default for name, default, _ in ast.literal_eval(table)}


def xml_arguments(name: str) -> dict[str, str]:
    """The <arg> declarations (name -> default) of a launch XML file."""
    root = ET.parse(LAUNCH / name).getroot()
    assert root.tag == "launch"
    return {arg.get("name"): arg.get("default") for arg in root.findall("arg")}


def test_colcon_build_installs_the_launch_files(colcon_install):
    share = colcon_install.prefix / "share" / "marl_ros" / "launch"
    for name in FILES:
        assert (share / name).read_bytes() == (LAUNCH / name).read_bytes(), name


def test_python_and_xml_launch_files_take_the_same_arguments():
    python, xml = python_arguments(), xml_arguments("train.launch.xml")
    assert set(python) == set(xml) == {"domain", "sims", "namespace_prefix", "seed", "record",
                                       "output", "params_file"}
    for name in python:
        if name != "params_file":  # '' (none) in Python; the shipped empty file in XML
            assert python[name] == xml[name], name
    assert xml["params_file"] == "$(find-pkg-share marl_ros)/launch/no_params.yaml"
    sim = xml_arguments("sim.launch.xml")
    assert {"domain", "namespace", "seed", "wait_for_subscribers", "params_file"} == set(sim)


def test_readme_params_file_is_the_helicopter_config():
    learner = yaml.safe_load(readme_params_file())["learner"]["ros__parameters"]
    assert learner == default_config("helicopter")["learners"]["gtd"]
    assert all(isinstance(v, float) for v in learner.values())  # rcl types them as doubles
