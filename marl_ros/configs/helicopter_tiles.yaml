# The helicopter with features that can express a hover controller: `marl-ros experiment
# --domain helicopter --config marl_ros/configs/helicopter_tiles.yaml` (merged over
# helicopter.yaml). The same settings as paper.yaml's fig1c; its results are in
# docs/results/results.md.
features:
  # Tile coding over the per-axis pairs (xerr, u), (yerr, v), (zerr, w), (qx, p), (qy, q),
  # (qz, r): 4 tilings of 6 x 6 tiles each, F = 865, 25 active. A control's effect depends on
  # an error AND its rate together (the LQR reference is linear in those pairs); the RBFs per
  # state entry of helicopter.yaml add them up instead.
  name: helicopter_tiles
  tilings: 4
  tiles: 6
run:
  steps: 1000000
  eval_every: 50000
learners:
  gtd:
    # alpha / sum|phi|: the step per active tile does not depend on how many are active.
    step_size: normalized
    alpha: 0.2          # the tuning protocol's choice (seeds 100-104)
    epsilon: 0.02
    # Q-learning's target: exploring moves near a crash do not drag the value of the state.
    target: greedy
    lambda1: 1.0e-4
    lambda2: 1.0e-4
