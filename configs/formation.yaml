# Text experiment 1 of Section V (Fig. V.1): six Creates reach a hexagon while avoiding each
# other and keeping the network connected, with control law IV.16. Gains: Table V.1, column
# "Exp 4" (the only column with formation + avoidance and ᾱ = 1; docs/experiments.md).
# Start: 2×3 grid, 0.75 m spacing (> R, no avoidance at t = 0), λ2 = 3.594. Goals: hexagon of
# radius 1 m, λ2(x_d) = 2.007 ≥ ᾱ (Remark 1). R2 and R6 swap sides and R3 passes between them,
# so robots 2, 3 and 6 follow curved paths, as in the paper.
name: formation
description: Text experiment 1 (Table V.1 column Exp 4) - six robots into a hexagon
paper:
  table_column: Exp 4
  text_experiment: "1"
  notes: Fig. V.1. Robots 2, 3, 6 curve around each other; λ2 decreases but stays above ᾱ.
robots:
  - {id: 1, start: {x: -0.75, y:  0.375, theta_deg: 0}, goal: [-0.5,  0.8660254]}   # 120°
  - {id: 2, start: {x:  0.0,  y:  0.375, theta_deg: 0}, goal: [ 0.5, -0.8660254]}   # 300°
  - {id: 3, start: {x:  0.75, y:  0.375, theta_deg: 0}, goal: [ 1.0,  0.0]}         # 0°
  - {id: 4, start: {x: -0.75, y: -0.375, theta_deg: 0}, goal: [-1.0,  0.0]}         # 180°
  - {id: 5, start: {x:  0.0,  y: -0.375, theta_deg: 0}, goal: [-0.5, -0.8660254]}   # 240°
  - {id: 6, start: {x:  0.75, y: -0.375, theta_deg: 0}, goal: [ 0.5,  0.8660254]}   # 60°
control: {k_c: 1.0, k_f: 1.0, k_a: 0.1, K_theta: 5.0, k_p: 1.0, alpha_bar: 1.0, alpha_lower: 0.0,
          rho1: 0.7, rho2: 2.3, R: 0.7, r: 0.4}
limits: {v_max: 0.3, omega_max: 3.0}
# Released as soon as each robot's link-state view holds every robot (no fixed hold: the estimate
# is exact from then on; docs/decisions.md §31). The paper held its robots about 9 s for Yang's
# estimator to settle; configs/table_v1_*.yaml keep that timing.
# States to peers at 25 Hz, commands at 100 Hz from each robot's own fresh pose: a quarter
# of the messages each agent hears; simulate, lockstep and the delay/loss grid hold the
# paper's claims with it (docs/decisions.md §23).
state_every: 4
duration_s: 20.0  # within 5 cm of the hexagon by 6.4 s (simulate), then holding it
seed: 1
