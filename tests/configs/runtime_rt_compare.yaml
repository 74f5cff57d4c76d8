# runtime_three with a release that depends on the hold time only (tests/test_e2e_runtime_extra.py,
# real time vs `fiedler simulate`). The settling test on λ̂2 (release.tolerance) makes the release
# frame depend on message timing, which real time does not reproduce; with huge tolerances every
# robot releases at frame hold_s·rate_hz in both runs, and what remains to compare is the motion.
name: runtime_rt_compare
description: "3 robots, short formation move, release by hold time, real time vs simulator"
robots:
  - {id: 1, start: {x: 0.0, y: 0.0, theta_deg: 0}, goal: [0.4, 0.2]}
  - {id: 2, start: {x: 0.9, y: 0.0, theta_deg: 90}, goal: [1.3, 0.2]}
  - {id: 3, start: {x: 0.45, y: 0.78, theta_deg: 180}, goal: [0.85, 0.98]}
rate_hz: 100
duration_s: 7
seed: 3
release: {hold_s: 1.0, window_s: 0.5, tolerance: 1.0e+9, neighbor_tolerance: 1.0e+9}
