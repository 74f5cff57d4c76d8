# Remark 2: a desired formation that is itself disconnected (two clusters of three goals 5.2 m
# apart, far beyond ρ2 = 2.3 m). "Finite errors in formation yield finite control effort", so the
# barrier of IV.3 wins and the network never disconnects; the formation errors stay large.
# Gains: Table V.1 column Exp 4.
name: remark2_disconnected
description: Remark 2 - disconnected desired formation, the network stays connected
paper:
  text_experiment: Remark 2 (Section IV-C)
robots:
  - {id: 1, start: {x: -0.75, y:  0.375, theta_deg: 0}, goal: [-2.6,  0.6]}
  - {id: 2, start: {x:  0.0,  y:  0.375, theta_deg: 0}, goal: [ 2.6,  0.6]}
  - {id: 3, start: {x:  0.75, y:  0.375, theta_deg: 0}, goal: [ 2.6, -0.6]}
  - {id: 4, start: {x: -0.75, y: -0.375, theta_deg: 0}, goal: [-2.6, -0.6]}
  - {id: 5, start: {x:  0.0,  y: -0.375, theta_deg: 0}, goal: [-3.4,  0.0]}
  - {id: 6, start: {x:  0.75, y: -0.375, theta_deg: 0}, goal: [ 3.4,  0.0]}
control: {k_c: 1.0, k_f: 1.0, k_a: 0.1, K_theta: 5.0, k_p: 1.0, alpha_bar: 1.0, alpha_lower: 0.0,
          rho1: 0.7, rho2: 2.3, R: 0.7, r: 0.4}
limits: {v_max: 0.3, omega_max: 3.0}
# Released as soon as each robot's link-state view holds every robot (no fixed hold: the estimate
# is exact from then on; docs/decisions.md §31). The paper held its robots about 9 s for Yang's
# estimator to settle; configs/table_v1_*.yaml keep that timing.
duration_s: 60.0
seed: 6
