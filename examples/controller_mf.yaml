# The paper's multi-fidelity controller study (Prob. "multifid-formulation") on the built-in
# reference plant: minimize the Weibull-weighted tower-base DEL_t over the pitch-controller
# and floating-feedback gains, subject to max(omega_g) <= 1.25 omega_g,rated.
# Small enough for about a minute on two cores:  dfsm run examples/controller_mf.yaml
name: controller_mf
kind: controller
fidelity: multi
variables:
  - {name: omega_pc,  lower: 0.1,   upper: 0.3, x0: 0.18, units: rad/s}
  - {name: zeta_pc,   lower: 0.6,   upper: 3.0, x0: 2.2,  units: "-"}
  - {name: Fl_Kp,     lower: -40.0, upper: 0.0, x0: -4.9, units: s}
  - {name: ptfm_freq, lower: 0.0,   upper: 0.4, x0: 0.2,  units: rad/s}
objectives: [del_t]
constraints:
  - {name: overspeed_ratio, upper: 1.25}
load_cases:
  mean_winds: [12, 14, 16]   # rated region, where the pitch controller acts
  seeds: 1
  duration: 300              # s, transient included
  transient: 100
  dt: 0.05                   # s, inputs and controller step
  waves: {hs: 2.0, tp: 9.0, gamma: 3.3}
  weibull: {k: 2.0, mean: 10.0}
hf:
  backend: reference         # the built-in nonlinear stand-in for OpenFAST
controller:
  low: fast                  # vectorized FastRosco at low fidelity, compiled ROSCO at high
dfsm:
  build:                     # fit the DFSM on the HF runs at x0 (they are also the HF evaluation of x0)
    at: x0
    fit: {margin: 0.01}
optimizer:
  # one first-order consistent trust region: at every accepted centre the HF slope comes from
  # forward differences of 5 % of each range (one batch of 4 HF points, one HF time on 4 hifi
  # workers), the DFSM is corrected to match HF value and slope there (objective and
  # overspeed constraint); a step whose predicted reduction the DEL noise (noise: 0.002 of the
  # x0 value) could explain costs no HF run, and the run stops converged only on a
  # criticality test at the minimum radius; reaching max_hf first is reported as
  # "converged: no - HF budget of 40 reached"
  trust_region: {initial_radius: 0.25, fd_step: 0.05, radius_tol: 0.02, gtol: 0.001, noise: 0.002}
  max_hf: 40                 # distinct HF evaluations (x0 included): a safety budget
  subproblem: {solver: batched, rounds: 4}   # few, large LF batches
