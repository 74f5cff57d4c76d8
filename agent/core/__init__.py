"""The pure core: the paper's maths with no I/O, no clock and no globals.

graph (II.1-II.2), connectivity (the centralized IV.2 and Section III), estimator (Yang et
al. lambda2 estimator), linkstate, rounds and exchange (the estimator stage), unicycle
(IV.17, wheel speeds), kernels (the compiled control step: IV.3, IV.14-IV.20) and tick (one
agent's step, and its batched form for the simulator). It takes plain parameters
(agent.params builds them from the config); everything outside this package is a shell.
"""
