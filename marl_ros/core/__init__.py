"""The math, knowing nothing of ROS or of the simulators: validated parameters (`params`),
state features (`features`), the relationship Omega of Eq. 11 (`omega`), acting (`acting`), the
transition records (`transitions`), the learners of Algorithms 3 and 4 (`learner_base`, `td`,
`lspi`, by name in `learners`) and the per-step protocol that drives them (`agent`)."""
