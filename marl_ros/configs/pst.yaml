# PST, 3 UAVs (paper Fig. 1b: GTD with vs. without the relationship, first 200,000 steps).
# Defaults of `marl-ros experiment --domain pst`; `--config FILE` merges over this file.
default_algo: gtd
domain_params:
  n_uavs: 3
features: {}            # independent discretization + bias: F = 58, d = 174 (13 active)
run:
  steps: 200000
  eval_every: 10000
  eval_episodes: 10
  eval_max_steps: null  # the domain's cap (1000)
  seeds: 20
learners:
  # 13 active binary features: alpha * ||phi||^2 = 0.4 with alpha 0.03 (alpha 0.1 gives 1.3 and
  # the greedy policy swings between crashing and idling). SARSA target, epsilon 0.1 per UAV.
  # What it learns (tried alpha 0.01-0.1, epsilon 0.1-1.0, SARSA and greedy targets, gq): within
  # ~10,000 steps the greedy policy stops crashing (random policy: about -55 per episode) and
  # keeps the UAVs safe at base (return 0); no setting found the surveillance reward in 200,000
  # steps: each UAV's own epsilon-greedy exploration almost never sends two of them out together.
  gtd:
    alpha: 0.03
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  gq:
    alpha: 0.03
    beta: 0.003
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  lspi:
    epsilon: 0.1
    lambda1: 1.0e-8
    lambda2: 1.0e-8
    omega_floor: 0.01
    batch_size: 5000
  lstdq:
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
    omega_floor: 0.01
    batch_size: 5000
