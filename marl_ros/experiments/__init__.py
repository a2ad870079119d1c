"""In-process runs (no ROS): one run and its greedy evaluation, seed batches, `marl-ros
experiment`, `marl-ros reproduce`, statistics, plots and the `marl-ros demo` tour."""
