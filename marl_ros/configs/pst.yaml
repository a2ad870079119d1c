# PST, 3 UAVs (paper Fig. 1b: GTD with vs. without the relationship, first 200,000 steps).
default_algo: gtd
domain_params:
  n_uavs: 3
features: {}            # independent discretization + bias: F = 58, d = 174
run:
  steps: 200000
  eval_every: 10000
  eval_episodes: 10
  eval_max_steps: null  # the domain's cap (1000)
  seeds: 20
learners:
  gtd:
    alpha: 0.03
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  gq:
    alpha: 0.03
    beta: 0.01
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  lspi:
    epsilon: 0.1
    lambda1: 1.0e-8
    lambda2: 1.0e-8
    batch_size: 5000
  lstdq:
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
    batch_size: 5000
