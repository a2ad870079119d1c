# Defaults of `marl-ros experiment --gym-id ID` without `--domain`: any Gymnasium env with a
# MultiDiscrete action space (marl_ros.sims.gym_domain.GymDomain); `--config FILE` merges over
# this file. With `--domain NAME` the run takes that domain's defaults instead.
default_algo: gtd
domain_params: {}       # the env's make kwargs
features: {}            # Gaussian RBFs over the Box (5 centers per entry, scale = its bound)
run:
  steps: 20000
  eval_every: 2000
  eval_episodes: 5
  eval_max_steps: null  # the env's episode cap
  seeds: 3
learners:
  # RBFs plus a bias have ||phi||^2 of about 1 + D/2: alpha 0.05 keeps alpha ||phi||^2 below 1
  # for a few state entries; lower it for long states.
  gtd:
    alpha: 0.05
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
  gq:
    alpha: 0.05
    beta: 0.005
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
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
    omega_floor: 0.01
    batch_size: 500
    keep_samples: true
