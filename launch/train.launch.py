"""Train with sims and a learner as ROS 2 nodes (installed to share/marl_ros/launch):

    ros2 launch marl_ros train.launch.py domain:=pst sims:=2
    ros2 launch marl_ros train.launch.py domain:=helicopter params_file:=heli.yaml \
        record:=true output:=heli.mcap

Starts `sims` simulators of `domain` in the namespaces /sim0, /sim1, ... (`namespace_prefix`;
sim k gets seed `seed` + k), one `learner` serving them all (its `sims` parameter lists the
namespaces; with several it acts once every sim has sent its first observation) and, with
record:=true, the `recorder` writing every topic to `output`. `params_file` goes to every
node after the launch's own values, so its values win (key its entries by node name:
`learner`, `/**/pst_sim`, `recorder`; `ros2 run ... --help` lists each node's parameters).
The learner uses its own defaults unless `params_file` sets its hyper-parameters (the
recommended ones are in marl_ros/configs/<domain>.yaml). When the learner stops (max_steps,
max_episodes) everything stops. train.launch.xml is the same for up to 4 sims.
"""

from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.launch_description import LaunchDescription
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from marl_ros.sims import DOMAINS

ARGUMENTS = (
    ("domain", "gridworld", "the simulated domain: gridworld, pst or helicopter"),
    ("sims", "1", "number of sims, in the namespaces /<namespace_prefix>0 .. (at least 1)"),
    ("namespace_prefix", "sim", "the sims' namespaces are /<namespace_prefix><k>"),
    ("seed", "0", "run seed: sim k gets seed + k, the learner seed"),
    ("record", "false", "true: the recorder writes every topic to `output`"),
    ("output", "train.mcap", "the recording (MCAP file) when record:=true"),
    ("params_file", "", "a ROS parameter file for every node (its values win); '' = none"),
)


def _nodes(context) -> list:
    """The sims, the learner and (record:=true) the recorder, from the launch arguments."""
    arg = {name: LaunchConfiguration(name).perform(context) for name, _, _ in ARGUMENTS}
    if arg["domain"] not in DOMAINS:
        raise ValueError(f"domain must be one of {', '.join(DOMAINS)}, got {arg['domain']!r}")
    if not arg["sims"].isdigit() or int(arg["sims"]) < 1:
        raise ValueError(f"sims must be a whole number of at least 1, got {arg['sims']!r}")
    if not arg["seed"].isdigit():
        raise ValueError(f"seed must be a whole number, got {arg['seed']!r}")
    record = arg["record"].lower() in ("true", "1", "yes")
    seed = int(arg["seed"])
    namespaces = [f"/{arg['namespace_prefix']}{k}" for k in range(int(arg["sims"]))]
    user = [arg["params_file"]] if arg["params_file"] else []
    nodes = [
        Node(package="marl_ros", executable=f"{arg['domain']}_sim", namespace=ns,
             output="screen",
             # the first observation waits for the learner (and the recorder) to listen
             parameters=[{"seed": seed + k, "wait_for_subscribers": 2 if record else 1}, *user])
        for k, ns in enumerate(namespaces)]
    nodes.append(Node(
        package="marl_ros", executable="learner", output="screen", on_exit=Shutdown(),
        parameters=[{"seed": seed, "wait_for_all_sims": len(namespaces) > 1,
                     # with a recorder: act once it hears the episodes
                     "wait_for_subscribers": 1 if record else 0},
                    *user, {"sims": namespaces}]))
    if record:
        nodes.append(Node(package="marl_ros", executable="recorder", output="screen",
                          arguments=["-o", arg["output"]], parameters=user))
    return nodes


def generate_launch_description() -> LaunchDescription:
    """The launch arguments and the nodes they describe."""
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=meaning)
          for name, default, meaning in ARGUMENTS),
        OpaqueFunction(function=_nodes),
    ])
