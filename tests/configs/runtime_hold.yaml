# 3 robots whose goals are their starts, for the runtime e2e tests (tests/test_e2e_runtime.py):
# the controller holds them still, so any motion would be caused by something else (garbage).
name: runtime_hold
description: "3 robots holding still at their goals"
robots:
  - {id: 1, start: {x: 0.0, y: 0.0, theta_deg: 0}, goal: [0.0, 0.0]}
  - {id: 2, start: {x: 0.9, y: 0.0, theta_deg: 90}, goal: [0.9, 0.0]}
  - {id: 3, start: {x: 0.45, y: 0.78, theta_deg: 180}, goal: [0.45, 0.78]}
rate_hz: 100
duration_s: 6
seed: 3
release: {hold_s: 1.0, window_s: 1.0}
