"""`marl-ros reproduce`: the paper's experiments with many seeds, from one config file.

Runs Fig. 1(a) GridWorld/LSPI, 1(b) PST/GTD, 1(c) helicopter/GTD (the methods paper.yaml lists,
on the same seeds), records the helicopter positions visited in 1(c)'s training (Fig. 2), the sum
of |Omega| over learning in all three (Fig. 3), PST with 2, 3, 4 and 6 UAVs at one budget (Fig.
4: does the relationship help more as the number of sub-actions grows?), and a lambda2 x
step-size sensitivity sweep. Every hyper-parameter comes from `marl_ros/configs/paper.yaml` (or
`--config FILE`); seeds are seed_start .. seed_start + n - 1 (`--seed-start`, default 0, e.g.
fresh seeds for results tuned on others). Each run is one
`marl_ros.experiments.runs.run_seed` (its training, seeding and greedy evaluation protocol); the
runs are spread over `--jobs` processes, longest first, or over a Ray cluster with
`--ray-address` (`marl_ros.experiments.scheduler`).

Writes to `--out`: per figure the CSV behind it and a PNG (mean with a 95 % confidence band;
the curves CSVs also hold `reached_cap`, the fraction of greedy episodes that reached the
episode cap: for the helicopter, the hover rate),
sweep.csv / sweep_cells.csv / sweep.png, parameters.json (the resolved parameters of every run),
run.json (command, wall time, versions) and results.md, whose every number is computed from the
CSVs (`report.write_results` can be re-run on a results directory alone).

The rooms: `plan` (paper config, figure configurations, tasks, Fig. 4's groups, sweep cells),
`execution` (the tasks through the scheduler, the CSVs), `analysis` (the statistics behind
results.md), `report` (results.md), `figures` (the PNGs) and `command` (`reproduce()` and the
command line).
"""
