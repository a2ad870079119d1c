# Helicopter hover, 3 sub-actions (paper Fig. 1c: GTD with vs. without the relationship).
default_algo: gtd
domain_params:
  noise_level: 1.0
features:
  name: helicopter      # Gaussian RBFs per state entry + bias: F = 12 * 9 + 1 = 109, d = 436
  centers: 9
  scales: [20.0, 20.0, 20.0, 10.0, 10.0, 10.0, 4.0, 4.0, 4.0, 0.13, 0.13, 0.13]
run:
  steps: 100000
  eval_every: 10000
  eval_episodes: 3
  eval_max_steps: null
  seeds: 10
learners:
  gtd:
    alpha: 0.01
    epsilon: 0.05
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  gq:
    alpha: 0.01
    beta: 0.001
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
