"""ament_python package `marl_ros`: the layered Python package `marl_ros` (core, sims,
experiments, ros, recording, cli; see docs/architecture.md) and `sim_nodes`, the facade under
the domain spec's name."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "marl_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["marl_ros", "marl_ros.*", "sim_nodes", "sim_nodes.*"]),
    package_data={"marl_ros.sims": ["maps/*.txt"], "marl_ros": ["configs/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/msg_docs", glob("msg_docs/*.md")),
        # `ros2 launch marl_ros train.launch.py` finds them here
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py") + glob("launch/*.launch.xml")
                                           + glob("launch/*.yaml"))),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="marl_ros maintainers",
    maintainer_email="maintainers@marl-ros.org",
    description="Multi-action RL with learned sub-action relationships, as a ROS 2 service.",
    license="Apache-2.0",
    python_requires=">=3.10",
    extras_require={"ray": ["ray[default]"],
                    "gym": ["gymnasium>=1.0,<2", "pettingzoo>=1.24,<2"]},
    entry_points={
        "console_scripts": [
            "marl-ros = marl_ros.cli:main",
            "gridworld_sim = marl_ros.ros.sim_node:main_gridworld",
            "pst_sim = marl_ros.ros.sim_node:main_pst",
            "helicopter_sim = marl_ros.ros.sim_node:main_helicopter",
            "learner = marl_ros.ros.learner_node:main",
            "recorder = marl_ros.recording.recorder:main",
            "replay = marl_ros.recording.replay:main",
        ],
    },
)
