# PST in the form that learns: `marl-ros experiment --domain pst --config
# marl_ros/configs/pst_team.yaml` (merged over pst.yaml, the paper's form, which never leaves
# base). The same settings as paper.yaml's fig1b, with the reasons; the numbers behind them
# are in docs/results/results.md ("Discussion", and the ablation under "Tuning").
features:
  # One-hots of every pair of UAV locations and of each UAV's own (location, fuel, actuator,
  # sensor) pairs, next to the independent discretization: F = 430, 34 active. Surveillance
  # pays only while one UAV is at COMMS and another at SURVEIL, and a UAV's right move
  # depends on its fuel and location together: a sum of per-variable weights cannot say so.
  name: pst_pairs
  pairs: [locations, uav]
learners:
  gtd:
    # The team reward: each UAV's learner sees the sum of the per-UAV rewards. With its own
    # reward, a UAV that flies out pays the fuel while the pay-off needs a partner out too,
    # so every UAV learns to stay at base (relative overgeneralization).
    rewards: summed
    # Q-learning's target: the value of the greedy next move, not of the exploring one.
    target: greedy
    # RLPy's step size: alpha (N0 + 1) / (N0 + (episodes + 1)^1.1) / sum|phi| (34 active
    # features would make a constant 0.03 far too large), as RLPy's own PST agents use it.
    step_size: boyan
    boyan_n0: 3000.0
    alpha: 0.8          # the tuning protocol's choice for every method (seeds 100-104)
    epsilon: 0.1
    lambda1: 1.0e-4
    lambda2: 1.0e-4
