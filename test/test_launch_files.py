"""The launch files and README's parameter file, without the ros2 tools (test_ros2_cli.py
runs them with `ros2 launch` and `ros2 run`): `colcon build` installs the launch files where
`ros2 launch marl_ros FILE` looks, the XML files are well formed, train.launch.py and
train.launch.xml take the same arguments with the same defaults, README's optional
helicopter.params.yaml (the learner takes configs/<domain>.yaml by itself) holds the helicopter
config's learner values, and README lists the learner's runtime parameters and services."""

from __future__ import annotations

import ast
import re
import xml.etree.ElementTree as ET

import yaml
from conftest import REPO_ROOT
from ros2_cli_helpers import readme_params_file

from marl_ros.experiments.config import default_config
from marl_ros.ros.learner_control import RUNTIME_PARAMS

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


def test_readme_lists_the_runtime_parameters_and_a_call_of_each_service():
    readme = (REPO_ROOT / "README.md").read_text()
    section = readme[readme.index("## With the ros2 command line"):]
    section = section[:section.index("\n## ")]
    listed = re.search(r"`ros2 param set`\nchanges (.*?) \(checked", section, re.S)
    assert listed, "README's ros2 section does not list the runtime parameters"
    assert re.findall(r"`(\w+)`", listed.group(1)) == list(RUNTIME_PARAMS)
    for service, kind in (("save_checkpoint", "Trigger"), ("set_learning", "SetBool"),
                          ("reset", "Trigger")):
        assert f"ros2 service call /learner/{service} std_srvs/srv/{kind}" in section, service
    for doc in ("msg_docs/learner_control.md", "msg_docs/diagnostics.md"):
        assert f"]({doc})" in section and (REPO_ROOT / doc).is_file(), doc
    defaults = section[section.index("**Per-domain defaults.**"):].split("\n\n")[0]
    assert "marl_ros/configs/<domain>.yaml" in defaults and "`--params-file`) win" in defaults
