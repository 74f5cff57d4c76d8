# Connected at the start (1 m < rho2), disconnected later: the connectivity term is off.
# For the exit-code tests (tests/test_e2e_verdict.py).
name: split
description: two robots drive apart with the connectivity term off (k_c = 0)
robots:
  - {id: 1, start: {x: 0.0, y: 0.0, theta_deg: 180}, goal: [-2.0, 0.0]}
  - {id: 2, start: {x: 1.0, y: 0.0, theta_deg: 0}, goal: [3.0, 0.0]}
control: {k_c: 0.0, k_f: 1.0, k_a: 0.1, rho1: 0.7, rho2: 2.3, R: 0.7, r: 0.4}
release: {hold_s: 0.5}
duration_s: 12.0
