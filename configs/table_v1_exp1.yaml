# Table V.1 column "Exp 1": connectivity + avoidance only (k_f = 0) with ᾱ = 20 read as a λ2
# threshold (IV.3b). Since λ2 ≤ N = 6 < 20, β2 ≤ 1 − 400/36 = −10.1 always: the connectivity
# term acts as a permanently active maximiser, and the team aggregates as far as avoidance
# allows (λ2 ≈ 5.6 < 6; λ2 = 6 is geometrically impossible with r = 0.4, ρ1 = 0.7). The text
# describes no such experiment; docs/experiments.md explains the mapping and the det M reading.
name: table_v1_exp1
description: Table V.1 column Exp 1 - aggregation under a never-satisfied threshold ᾱ = 20
paper:
  table_column: Exp 1
  text_experiment: none (column not described in the text)
robots:
  - {id: 1, start: {x: -1.62, y:  0.81, theta_deg: 0}}
  - {id: 2, start: {x:  0.03, y:  0.78, theta_deg: 0}}
  - {id: 3, start: {x:  1.58, y:  0.83, theta_deg: 0}}
  - {id: 4, start: {x: -1.57, y: -0.79, theta_deg: 0}}
  - {id: 5, start: {x: -0.02, y: -0.83, theta_deg: 0}}
  - {id: 6, start: {x:  1.61, y: -0.78, theta_deg: 0}}
control: {k_c: 1.0, k_f: 0.0, k_a: 0.1, K_theta: 5.0, k_p: 1.0, alpha_bar: 20.0, alpha_lower: 0.0,
          rho1: 0.7, rho2: 2.3, R: 0.7, r: 0.4}
limits: {v_max: 0.3, omega_max: 3.0}
release: {hold_s: 9.0}  # the paper's timing: robots released at about 9 s (Section V)
duration_s: 60.0
seed: 3
