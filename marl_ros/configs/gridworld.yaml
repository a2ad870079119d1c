# GridWorld 6x9-Wall, 2 sub-actions (paper Fig. 1a: LSPI with vs. without the relationship).
# Defaults of `marl-ros experiment --domain gridworld`; `--config FILE` merges over this file.
default_algo: lspi
domain_params:
  noise: 0.1
features: {}            # one-hot of the cell: F = 54, d = 162
run:
  steps: 5000           # LSPI: samples collected
  eval_every: 500
  eval_episodes: 10
  eval_max_steps: null  # the domain's cap (1000)
  seeds: 20
learners:
  # Eq. 8's data term is (1/T^2) sum_t (...)^2, i.e. about (1/T) x the mean squared residual, so
  # the lambdas must be far below 1/T: 1e-8 (1e-7 and 1e-6 over-regularize: the greedy policy
  # no longer reaches the goal in 5000 samples). Omega's floor 0.01 bounds Omega^-1 by 100: the
  # two sub-actions' values are nearly collinear (both carry the state value), and with the
  # default floor 1e-6 the relationship term pinned their action preferences together so that
  # 1 seed in 6 never found the goal. keep_samples: every policy iteration uses all samples so
  # far (with only the latest batch of 500 neither method reliably found the goal in 5000).
  lspi:
    epsilon: 0.1
    lambda1: 1.0e-8
    lambda2: 1.0e-8
    omega_floor: 0.01
    batch_size: 500
    keep_samples: true
  # LSTD-Q normalizes its data term by 1/T, so its lambdas are on the ordinary ridge scale.
  lstdq:
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
    omega_floor: 0.01
    batch_size: 500
    keep_samples: true
  # One-hot features (||phi|| = 1): alpha 0.1 is a stable TD step; reaches the goal in ~5000
  # steps. Regularizer decay per step alpha (lambda1 + lambda2 / w) ~ 5e-5.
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
