# The paper's experiments (shared spec "algorithms.md", table "The paper's experiments"), every
# hyper-parameter in one place. `marl-ros reproduce` reads this file (it ships inside the package,
# marl_ros/configs/paper.yaml, so an installed `marl-ros` finds it); nothing is taken from the
# per-domain defaults in marl_ros/configs/<domain>.yaml except what is spelled out here.
#
# The paper gives no step sizes, lambda values or seed counts; these are our choices.
# Learner parameters not listed under `hyper` keep the learner's documented defaults; the fully
# resolved parameters of every run are written to parameters.json next to the results.

methods: [mar, independent, plain]   # mar: learned Omega (Eq. 11); independent: Omega = I/N; plain: lambda2 = 0
                                     # (every figure's, unless it lists its own `methods:`)
seeds: 20                            # seeds 0..19, the same seeds for every method (paired)
seed_start: 0                        # the first seed (`--seed-start`): seeds seed_start .. seed_start + seeds - 1

figures:
  fig1a:
    title: "Fig. 1(a): GridWorld 6x9, 2 sub-actions, LSPI"
    domain: gridworld
    algo: lspi
    domain_params: {noise: 0.1}
    features: {}                     # one-hot of the cell: F = 54, d = 162
    hyper:
      epsilon: 0.1
      lambda1: 1.0e-8
      lambda2: 1.0e-8
      omega_eps: 1.0e-8
      omega_floor: 0.01
      batch_size: 500                # samples per policy iteration (Alg. 3's T)
      keep_samples: true             # each iteration fits on all samples so far
      policy_iterations: 10
      policy_tol: 1.0e-4
      alternations: 50
      alternation_tol: 1.0e-7
    run: {steps: 10000, eval_every: 500, eval_episodes: 10, eval_max_steps: null}
  fig1b:
    title: "Fig. 1(b): PST, 3 UAVs, GTD, first 200,000 steps"
    domain: pst
    algo: gtd
    domain_params: {n_uavs: 3}
    features: {}                     # independent discretization + bias: F = 58, d = 174
    hyper:
      alpha: 0.03
      epsilon: 0.1
      lambda1: 1.0e-4
      lambda2: 1.0e-4
      omega_eps: 1.0e-8
      omega_floor: 1.0e-6
      omega_every: 1
      regularizer_step: auto
      target: sarsa
    run: {steps: 200000, eval_every: 10000, eval_episodes: 10, eval_max_steps: null}
  fig1c:
    title: "Fig. 1(c): helicopter hover, 3 sub-actions, GTD"
    domain: helicopter
    algo: gtd
    domain_params: {noise_level: 1.0}
    features:                        # Gaussian RBFs per state entry + bias: F = 12 * 9 + 1 = 109, d = 436
      name: helicopter
      centers: 9
      scales: [20.0, 20.0, 20.0, 10.0, 10.0, 10.0, 4.0, 4.0, 4.0, 0.13, 0.13, 0.13]  # the termination limits
    hyper:
      alpha: 0.01
      epsilon: 0.05
      lambda1: 1.0e-4
      lambda2: 1.0e-4
      omega_eps: 1.0e-8
      omega_floor: 1.0e-6
      omega_every: 1
      regularizer_step: auto
      target: sarsa
    run: {steps: 100000, eval_every: 5000, eval_episodes: 3, eval_max_steps: null}

# Fig. 2: helicopter positions (xerr, yerr, zerr) visited during the training runs of fig1c,
# recorded every `record_every` training steps, for the methods listed, every seed.
fig2:
  source: fig1c
  methods: [mar, independent]
  record_every: 100

# Fig. 3: the sum of |Omega| entries over learning, from the curves of fig1a, fig1b, fig1c.

# Fig. 4: PST with more and more UAVs (N sub-actions, 3^N joint actions) at one fixed budget of
# training steps: does the relationship help more as the number of sub-actions grows? Every
# parameter not given here is `figure`'s (a PST figure); `run` and `hyper` are merged over its.
fig4:
  title: "Fig. 4: PST with 2, 3, 4 and 6 UAVs, GTD, one budget of training steps"
  figure: fig1b
  n_uavs: [2, 3, 4, 6]
  methods: [mar, independent]
  seeds: 20
  run: {steps: 200000, eval_every: 10000, eval_episodes: 10, eval_max_steps: null}

statistics:
  ci_level: 0.95                     # Student-t intervals over seeds
  fraction: 0.9                      # "steps to reach 90 % of the way from the initial to the final return"
  bootstrap_resamples: 2000          # seed bootstrap of the speed-up ratio
  bootstrap_seed: 0

# Sensitivity sweep: mar vs independent (paired over seeds) on a lambda2 x step-size grid per
# domain, shorter runs and fewer seeds than the figures. LSPI has no step size; its counterpart
# is the number of samples per policy iteration (batch_size). Every other parameter is the
# figure's.
sweep:
  seeds: 5
  methods: [mar, independent]
  domains:
    gridworld:
      figure: fig1a
      step_param: batch_size
      step_values: [250, 500, 1000]
      lambda2: [1.0e-8, 1.0e-6, 1.0e-4, 1.0e-2, 1.0]
      run: {steps: 3000, eval_every: 500, eval_episodes: 5, eval_max_steps: null}
    pst:
      figure: fig1b
      step_param: alpha
      step_values: [0.01, 0.03, 0.1]
      lambda2: [1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2, 1.0e-1]
      run: {steps: 20000, eval_every: 5000, eval_episodes: 5, eval_max_steps: null}
    helicopter:
      figure: fig1c
      step_param: alpha
      step_values: [0.001, 0.01, 0.1]
      lambda2: [1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2, 1.0e-1]
      run: {steps: 20000, eval_every: 5000, eval_episodes: 3, eval_max_steps: null}

# --quick: the same pipeline at toy size (for the test suite); merged over the above.
quick:
  seeds: 3
  figures:
    fig1a: {run: {steps: 600, eval_every: 200, eval_episodes: 2, eval_max_steps: 200}, hyper: {batch_size: 200}}
    fig1b: {run: {steps: 1500, eval_every: 500, eval_episodes: 2, eval_max_steps: 200}}
    fig1c: {run: {steps: 1000, eval_every: 500, eval_episodes: 1, eval_max_steps: 200}}
  fig2: {record_every: 20}
  fig4: {seeds: 3, run: {steps: 600, eval_every: 300, eval_episodes: 2, eval_max_steps: 100}}
  statistics: {bootstrap_resamples: 200}
  sweep:
    seeds: 2
    domains:
      gridworld: {step_values: [200, 300], lambda2: [1.0e-8, 1.0e-6, 1.0e-4, 1.0e-2, 1.0],
                  run: {steps: 400, eval_every: 200, eval_episodes: 1, eval_max_steps: 100}}
      pst: {step_values: [0.03, 0.1], run: {steps: 600, eval_every: 300, eval_episodes: 1, eval_max_steps: 100}}
      helicopter: {step_values: [0.01, 0.1], run: {steps: 400, eval_every: 200, eval_episodes: 1, eval_max_steps: 100}}
