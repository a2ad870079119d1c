# GridWorld 6x9-Wall, 2 sub-actions (paper Fig. 1a: LSPI with vs. without the relationship).
default_algo: lspi
domain_params:
  noise: 0.1
features: {}            # one-hot of the cell: F = 54, d = 162
run:
  steps: 10000
  eval_every: 500
  eval_episodes: 10
  eval_max_steps: null  # the domain's cap (1000)
  seeds: 10
learners:
  lspi:
    epsilon: 0.1
    lambda1: 1.0e-8
    lambda2: 1.0e-8
    omega_floor: 0.01
    batch_size: 500
    keep_samples: true
  lstdq:
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
    batch_size: 1000
  gtd:
    alpha: 0.1
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  gq:
    alpha: 0.1
    beta: 0.01
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
