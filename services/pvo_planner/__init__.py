"""PVO planner: cell-to-cell probabilistic velocity obstacles and the control rules.

``pvo`` computes the probability of collision in time of each candidate robot
velocity from a dynamic grid (eqs. (5)-(9)); ``control`` turns it into one
velocity command with the dynamic window, the safety test and the utility
(eqs. (10)-(12)).
"""
