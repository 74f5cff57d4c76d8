# Section III motivation example (Fig. IV.1): N = 5 robots with ρ1 = 0.2 m, ρ2 = 0.7 m under the
# pure log det M maximiser τ_k = ∇_{x_k} log det M; robot 1 holds still at (0.5, 0.5). Every
# robot is forced into the circle of radius ρ1 around robot 1, which is why a plain λ2/log det
# maximiser conflicts with formation tasks. A weak short-range avoidance (r = 5 cm) keeps the
# simulated robots from overlapping; it does not change the outcome.
name: section3_logdet
description: Section III - the log det maximiser pulls every robot inside ρ1 of robot 1
paper:
  text_experiment: Section III example (Fig. IV.1)
robots:
  - {id: 1, start: {x: 0.5,  y: 0.5,  theta_deg: 0}, pinned: true}
  - {id: 2, start: {x: 0.90, y: 0.60, theta_deg: 90}}
  - {id: 3, start: {x: 0.35, y: 0.90, theta_deg: 180}}
  - {id: 4, start: {x: 0.12, y: 0.30, theta_deg: -90}}
  - {id: 5, start: {x: 0.70, y: 0.15, theta_deg: 45}}
control: {mode: logdet, k_c: 1.0, k_f: 0.0, k_a: 0.001, K_theta: 5.0, k_p: 1.0,
          rho1: 0.2, rho2: 0.7, R: 0.1, r: 0.05}
limits: {v_max: 0.3, omega_max: 3.0}
release: {hold_s: 0.0}
duration_s: 40.0
seed: 5
