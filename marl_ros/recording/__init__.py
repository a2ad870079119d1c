"""Recording ROS 2 runs to MCAP and using the recordings.

- `mcap_io`: the writer (ros2 profile, rosbag2 schemas, QoS and metadata, chunked zstd, crash-safe
  chunks), the checked reader (`open_recording`) and `repair`;
- `msgdefs`, `qos`, `yaml_emit`: rosbag2's conventions for schema text, QoS and metadata.yaml;
- `recorder`, `replay`: the `recorder` and `replay` executables (`marl-ros record/replay`);
- `inspection`, `plot`, `offline`: `marl-ros inspect`, `plot`, `learn-offline` and `evaluate`;
- `commands`: the sub-parser the sub-commands that read one recording share;
- `pattern`: a publisher of known messages, for tests and `bench/recorder.py`.
"""
