# The tuning protocol (issue 12, item 7; `marl-ros tune`, marl_ros/experiments/tuning.py).
# Every method of a study gets the same budget: the same grid of points, each run on the same
# tuning seeds, never on the seeds the results report (0..19, `marl-ros reproduce`). A run's
# score is its mean greedy return over its last `score_points` evaluation points; a point's
# score is the mean over the tuning seeds; each method's best point goes into the figure's
# `method_hyper` in paper.yaml (by hand, committed with the tuning's output in
# docs/results/tuning/).
#
# `figure`: the paper.yaml figure whose configuration is the base; `set`: settings every point
# shares (dotted keys: hyper.*, features.*, domain_params.* or a run key such as steps);
# `method_set`: per-method settings that are not tuned; `grid`: the values searched (every
# combination).
#
# Budget: 5 tuning seeds (100-104) per point. The protocol takes any number (`--seeds 20` runs
# 100-119); 5 is what fitted the compute of the session that made the committed choice (the
# joint method then ran on the Python path, about 100 s per 200,000-step PST run).

seed_start: 100
seeds: 5
score_points: 3

studies:
  # PST: the shared settings are what the diagnosis (docs/results/results.md, "PST: why the
  # paper's form learns nothing") found the task needs: pairwise location and per-UAV
  # features, the team reward, a greedy (Q-learning) target and RLPy's boyan step size.
  pst:
    figure: fig1b
    methods: [mar, independent, plain, joint]
    set:
      features: {name: pst_pairs, pairs: [locations, uav]}
      hyper.step_size: boyan
      hyper.boyan_n0: 3000.0
      hyper.target: greedy
      hyper.rewards: summed
      steps: 200000
      eval_every: 10000
      eval_episodes: 10
    grid:
      hyper.alpha: [0.4, 0.8]
      hyper.epsilon: [0.05, 0.1]
  # Helicopter: tile coding over the per-axis pairs (position error with velocity, angle with
  # angular rate), the step normalized by sum|phi| and a greedy target; 100,000-step runs (the
  # figure trains 1,000,000). joint is not in this study: it has no compiled path, and its
  # 1,000,000-step runs on 20 seeds would take about a CPU-day on the Python path.
  helicopter:
    figure: fig1c
    methods: [mar, independent, plain]
    set:
      features: {name: helicopter_tiles, tilings: 4, tiles: 6}
      hyper.step_size: normalized
      hyper.target: greedy
      steps: 100000
      eval_every: 5000
      eval_episodes: 3
    grid:
      hyper.alpha: [0.05, 0.1, 0.2]
      hyper.epsilon: [0.02, 0.05]
  # PST ablation (not a tuning: the diagnosis of results.md): the decomposed learners with
  # each of the four changes of the `pst` study on or off, on the same tuning seeds.
  pst_ablation:
    figure: fig1b
    methods: [mar, independent]
    set: {steps: 200000, eval_every: 10000, eval_episodes: 10}
    grid:
      features: [{}, {name: pst_pairs, pairs: [locations, uav]}]
      hyper.rewards: [own, summed]
      hyper.target: [sarsa, greedy]
      variant.step:
        - {hyper.step_size: constant, hyper.alpha: 0.03}
        - {hyper.step_size: boyan, hyper.boyan_n0: 3000.0, hyper.alpha: 0.8}
