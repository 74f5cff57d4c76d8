# Table V.1 column "Exp 3": connectivity + avoidance only (k_f = 0) with ᾱ = 1. From a sparse
# grid (1.6 m spacing, perturbed by a few cm to break the symmetry that makes λ2 ≈ λ3 and
# slows the estimator; λ2 ≈ 0.42 < ᾱ) the robots close in until λ2 reaches ᾱ and then stop: Proposition IV.3's
# set E = {λ2 ≥ ᾱ}. Not described in the text; docs/experiments.md.
name: table_v1_exp3
description: Table V.1 column Exp 3 - connectivity regulated up to ᾱ = 1, then motion stops
paper:
  table_column: Exp 3
  text_experiment: none (column not described in the text)
robots:
  - {id: 1, start: {x: -1.62, y:  0.81, theta_deg: 0}}
  - {id: 2, start: {x:  0.03, y:  0.78, theta_deg: 0}}
  - {id: 3, start: {x:  1.58, y:  0.83, theta_deg: 0}}
  - {id: 4, start: {x: -1.57, y: -0.79, theta_deg: 0}}
  - {id: 5, start: {x: -0.02, y: -0.83, theta_deg: 0}}
  - {id: 6, start: {x:  1.61, y: -0.78, theta_deg: 0}}
control: {k_c: 1.0, k_f: 0.0, k_a: 0.1, K_theta: 5.0, k_p: 1.0, alpha_bar: 1.0, alpha_lower: 0.0,
          rho1: 0.7, rho2: 2.3, R: 0.7, r: 0.4}
limits: {v_max: 0.3, omega_max: 3.0}
release: {hold_s: 9.0}  # the paper's timing: robots released at about 9 s (Section V)
duration_s: 60.0
seed: 4
