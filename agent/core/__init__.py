"""The pure core: the paper's maths with no I/O, no clock and no globals.

graph (II.1-II.2), connectivity (IV.2, IV.3a-b, Section III), potentials (IV.14-IV.16),
estimator (Yang et al. lambda2 estimator), unicycle (IV.17-IV.20) and tick (one agent's
step, and its batched form for the simulator). Everything outside this package is a shell.
"""
