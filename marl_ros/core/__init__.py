"""The math, knowing nothing of ROS or of the simulators: validated parameters (`params`),
state features (`features`), the relationship Omega of Eq. 11 (`omega`), the learners of
Algorithms 3 and 4 (`learners`) and the per-step protocol that drives them (`agent`)."""
