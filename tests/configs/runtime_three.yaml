# Small 3-robot formation for the distributed-runtime e2e tests (tests/test_e2e_*.py).
# A triangle (side 0.9 m, λ2 ≈ 3 > ᾱ) translates by 0.4 m; short so the e2e suite stays fast.
name: runtime_three
description: "3 robots, short formation move, for the runtime e2e tests"
robots:
  - {id: 1, start: {x: 0.0, y: 0.0, theta_deg: 0}, goal: [0.4, 0.2]}
  - {id: 2, start: {x: 0.9, y: 0.0, theta_deg: 90}, goal: [1.3, 0.2]}
  - {id: 3, start: {x: 0.45, y: 0.78, theta_deg: 180}, goal: [0.85, 0.98]}
rate_hz: 100
duration_s: 10
seed: 3
release: {hold_s: 1.0, window_s: 1.0}
