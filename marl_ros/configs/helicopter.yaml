# Helicopter hover, 3 sub-actions (paper Fig. 1c: GTD with vs. without the relationship).
# Defaults of `marl-ros experiment --domain helicopter`; `--config FILE` merges over this file.
default_algo: gtd
domain_params:
  noise_level: 1.0
features:
  # Gaussian RBFs per state entry + bias: F = 12 * 9 + 1 = 109, d = 436. Centers span the
  # termination limits (20 m, 10 m/s, 4 rad/s, sin 7.5 deg of the quaternion): with centers
  # within 2 m / 2 m/s the greedy policy could not see a large drift and crashed by position
  # after ~300 steps; with these, 3 of 5 greedy episodes hovered the full 6000 steps after
  # 200,000 training steps (one seed).
  name: helicopter
  centers: 9
  scales: [20.0, 20.0, 20.0, 10.0, 10.0, 10.0, 4.0, 4.0, 4.0, 0.13, 0.13, 0.13]
run:
  steps: 200000
  eval_every: 20000
  eval_episodes: 3
  eval_max_steps: null  # the domain's cap (6000)
  seeds: 10
learners:
  # ||phi||^2 is about 5 (one to two RBFs per dimension plus the bias): alpha 0.01 (0.03 was
  # unstable, 0.005 similar but slower). epsilon 0.05: exploration crashes the helicopter.
  # The rewards' scale (crash ~ -4e6 per sub-action) does not matter: TD, the regularizer and
  # Omega are all invariant to it.
  gtd:
    alpha: 0.01
    epsilon: 0.05
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  gq:
    alpha: 0.01
    beta: 0.001
    epsilon: 0.05
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  lspi:
    epsilon: 0.05
    lambda1: 1.0e-8
    lambda2: 1.0e-8
    omega_floor: 0.01
    batch_size: 5000
  lstdq:
    epsilon: 0.05
    lambda1: 1.0e-4
    lambda2: 1.0e-4
    omega_floor: 0.01
    batch_size: 5000
