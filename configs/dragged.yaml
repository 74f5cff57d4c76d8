# Text experiment 2 of Section V (Fig. V.2, V.3): five robots drive to a line at y = −1.5 m;
# robot 4 has no goal and runs only connectivity + avoidance. It must not move until λ2 < ᾱ = 1,
# then it is "dragged" along to keep the network connected. Gains: Table V.1 column "Exp 2"
# (ᾱ = 1 is quoted in the text; R = 1.0, r = 0.45, k_a = 1).
# N = 6 (the text says both five and six; docs/experiments.md). Start found by constrained
# maximisation (docs/maths.md §6): λ2 = 4.53 > 4, robot 4 ≥ 1.09 m from everyone (> R).
# The goals are infeasible for ᾱ = 1 (five goals 1 m apart on a line have λ2 = 0.445 and at most
# 0.687 with robot 4 anywhere), so β2 never switches off and errors of ~0.2–0.3 m remain: that is
# the paper's maths, not a bug.
name: dragged
description: Text experiment 2 (Table V.1 column Exp 2) - robot 4 dragged to keep connectivity
paper:
  table_column: Exp 2
  text_experiment: "2"
  notes: Fig. V.2/V.3. Robot 4 reacts only once λ2 < 1; min λ2 > 0.5.
robots:
  - {id: 1, start: {x:  0.0,   y: 0.198, theta_deg: -90}, goal: [ 0.0, -1.5]}
  - {id: 2, start: {x:  0.706, y: 0.878, theta_deg: -90}, goal: [ 2.0, -1.5]}
  - {id: 3, start: {x: -0.268, y: 0.626, theta_deg: -90}, goal: [-1.0, -1.5]}
  - {id: 4, start: {x:  0.0,   y: 1.7,   theta_deg: -90}}
  - {id: 5, start: {x:  0.268, y: 0.626, theta_deg: -90}, goal: [ 1.0, -1.5]}
  - {id: 6, start: {x: -0.706, y: 0.878, theta_deg: -90}, goal: [-2.0, -1.5]}
control: {k_c: 1.0, k_f: 1.0, k_a: 1.0, K_theta: 5.0, k_p: 1.0, alpha_bar: 1.0, alpha_lower: 0.0,
          rho1: 0.7, rho2: 2.3, R: 1.0, r: 0.45}
limits: {v_max: 0.3, omega_max: 3.0}
# Released as soon as each robot's link-state view holds every robot (no fixed hold: the estimate
# is exact from then on; docs/decisions.md §31). The paper held its robots about 9 s for Yang's
# estimator to settle; configs/table_v1_*.yaml keep that timing.
duration_s: 50.0
seed: 2
