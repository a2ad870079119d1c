# The paper's experiments (shared spec "algorithms.md", table "The paper's experiments"), every
# hyper-parameter in one place. `marl-ros reproduce` reads this file (it ships inside the package,
# marl_ros/configs/paper.yaml, so an installed `marl-ros` finds it); nothing is taken from the
# per-domain defaults in marl_ros/configs/<domain>.yaml except what is spelled out here.
#
# The paper gives no step sizes, lambda values or seed counts; these are our choices.
# Learner parameters not listed under `hyper` keep the learner's documented defaults; the fully
# resolved parameters of every run are written to parameters.json next to the results.

methods: [mar, independent, plain, joint]  # mar: learned Omega (Eq. 11); independent: Omega = I/N;
                                     # plain: lambda2 = 0; joint: one Q over the product of the
                                     # sub-actions (the standard baseline; no relationship)
                                     # (every figure's, unless it lists its own `methods:`)
# the compiled path's numerics (`numerics` of a run; marl_ros/core/fast/sparse.py): sparse =
# products over the active features and the regularizer step applied lazily, Theta within
# 1e-12 relative of the exact path on the tested runs (or within what the run itself makes of
# a last-bit change) and the same actions; exact = the Python path's bits, about 2x slower
numerics: sparse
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
  # PST in the form that learns (results.md, "PST: what the paper's form lacks"; the ablation
  # in "Tuning"): pairwise features of the locations and of each UAV's own variables, the team
  # reward, a greedy (Q-learning) target and RLPy's boyan step size. The paper's own form (the
  # independent discretization, own rewards, SARSA, constant alpha 0.03) is the ablation's
  # first point: it never leaves base. alpha and epsilon per method: `marl-ros tune --only pst`.
  fig1b:
    title: "Fig. 1(b): PST, 3 UAVs, GTD, first 200,000 steps"
    domain: pst
    algo: gtd
    domain_params: {n_uavs: 3}
    features: {name: pst_pairs, pairs: [locations, uav]}  # F = 430, d = 1290 (34 active)
    hyper:
      alpha: 0.8
      epsilon: 0.1
      step_size: boyan               # alpha (N0 + 1) / (N0 + (episodes + 1)^1.1) / sum|phi|
      boyan_n0: 3000.0
      rewards: summed                # every UAV learns from the team's reward
      lambda1: 1.0e-4
      lambda2: 1.0e-4
      omega_eps: 1.0e-8
      omega_floor: 1.0e-6
      omega_every: 1
      regularizer_step: auto
      target: greedy
    method_hyper:                    # docs/results/tuning/tuning.json, study pst (seeds 100-104)
      mar: {alpha: 0.8, epsilon: 0.1}
      independent: {alpha: 0.8, epsilon: 0.1}
      plain: {alpha: 0.8, epsilon: 0.1}
      joint: {alpha: 0.8, epsilon: 0.1}
    run: {steps: 200000, eval_every: 10000, eval_episodes: 10, eval_max_steps: null}
  # The helicopter in a form that can hover: tile coding over the per-axis pairs (position
  # error with velocity, angle with angular rate; the RBFs per state entry could not express
  # which control a state needs), the step normalized by sum|phi| and a greedy target, for
  # 1,000,000 steps. alpha and epsilon per method: `marl-ros tune --only helicopter`. joint is
  # not run here: it was left out while it had no compiled path (20 runs of 1,000,000 steps on
  # the Python path: about a CPU-day) and has no tuned alpha and epsilon for this domain yet;
  # compiled, it runs about 33,000 steps per CPU-second here (mar: 63,000).
  fig1c:
    title: "Fig. 1(c): helicopter hover, 3 sub-actions, GTD, 1,000,000 steps"
    domain: helicopter
    algo: gtd
    methods: [mar, independent, plain]
    domain_params: {noise_level: 1.0}
    features: {name: helicopter_tiles, tilings: 4, tiles: 6}  # 6 pairs x 4 tilings x 6 x 6 tiles + bias: F = 865, d = 3460
    hyper:
      alpha: 0.1
      epsilon: 0.05
      step_size: normalized          # alpha / sum|phi| (25 active features)
      lambda1: 1.0e-4
      lambda2: 1.0e-4
      omega_eps: 1.0e-8
      omega_floor: 1.0e-6
      omega_every: 1
      regularizer_step: auto
      target: greedy
    method_hyper:                    # docs/results/tuning/tuning.json, study helicopter (seeds 100-104)
      mar: {alpha: 0.2, epsilon: 0.02}
      independent: {alpha: 0.2, epsilon: 0.05}
      plain: {alpha: 0.2, epsilon: 0.02}
    run: {steps: 1000000, eval_every: 50000, eval_episodes: 3, eval_max_steps: null}

# Fig. 2: helicopter positions (xerr, yerr, zerr) visited during the training runs of fig1c,
# recorded every `record_every` training steps, for the methods listed, every seed.
fig2:
  source: fig1c
  methods: [mar, independent]
  record_every: 1000

# Fig. 3: the sum of |Omega| entries over learning, from the curves of fig1a, fig1b, fig1c.

# Fig. 4: PST with more and more UAVs (N sub-actions, 3^N joint actions) at one fixed budget of
# training steps: does the relationship help more as the number of sub-actions grows? Every
# parameter not given here is `figure`'s (a PST figure); `run` and `hyper` are merged over its.
fig4:
  title: "Fig. 4: PST with 2, 3 and 4 UAVs, GTD, one budget of training steps"
  figure: fig1b
  # 6 UAVs left out: joint's 729 joint actions (Theta of 731,000 entries) run at about 600
  # steps per CPU-second even compiled (the gemv of Q over all of them every step), about 3
  # CPU-minutes per 100,000-step run.
  n_uavs: [2, 3, 4]
  methods: [mar, independent, joint]
  seeds: 5
  run: {steps: 100000, eval_every: 10000, eval_episodes: 5, eval_max_steps: null}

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
      step_values: [0.2, 0.4, 0.8]
      lambda2: [1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2, 1.0e-1]
      run: {steps: 20000, eval_every: 5000, eval_episodes: 5, eval_max_steps: null}
    helicopter:
      figure: fig1c
      step_param: alpha
      step_values: [0.05, 0.1, 0.2]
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
  fig4: {n_uavs: [2, 3, 4, 6], seeds: 3,
         run: {steps: 600, eval_every: 300, eval_episodes: 2, eval_max_steps: 100}}
  statistics: {bootstrap_resamples: 200}
  sweep:
    seeds: 2
    domains:
      gridworld: {step_values: [200, 300], lambda2: [1.0e-8, 1.0e-6, 1.0e-4, 1.0e-2, 1.0],
                  run: {steps: 400, eval_every: 200, eval_episodes: 1, eval_max_steps: 100}}
      pst: {step_values: [0.4, 0.8], run: {steps: 600, eval_every: 300, eval_episodes: 1, eval_max_steps: 100}}
      helicopter: {step_values: [0.05, 0.1], run: {steps: 400, eval_every: 200, eval_episodes: 1, eval_max_steps: 100}}
