# A start state the config accepts (1.6 m apart > r, connected) that ends in a collision:
# the avoidance term is off. For the exit-code tests (tests/test_e2e_verdict.py).
name: collide
description: two robots swap places head-on with the avoidance term off (k_a = 0)
robots:
  - {id: 1, start: {x: 0.0, y: 0.0, theta_deg: 0}, goal: [1.6, 0.0]}
  - {id: 2, start: {x: 1.6, y: 0.0, theta_deg: 180}, goal: [0.0, 0.0]}
control: {k_c: 1.0, k_f: 1.0, k_a: 0.0, rho1: 0.7, rho2: 2.3, R: 0.7, r: 0.4}
release: {hold_s: 0.5}
duration_s: 8.0
