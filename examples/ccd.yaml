# Nested control co-design (paper, "Multi-Objective Controller Optimization From a Control
# Co-Design Perspective") on the reference plant: for each column spacing, update the DFSM
# from the nominal one with fewer, shorter HF runs, then solve weighted-sum problems of the
# normalized DEL_t and generator-speed std with the multi-fidelity trust region.
#   dfsm run examples/ccd.yaml
name: ccd
kind: ccd
fidelity: multi
variables:
  - {name: omega_pc,  lower: 0.1,   upper: 0.3, x0: 0.18, units: rad/s}
  - {name: zeta_pc,   lower: 0.6,   upper: 3.0, x0: 2.2,  units: "-"}
  - {name: Fl_Kp,     lower: -40.0, upper: 0.0, x0: -4.9, units: s}
  - {name: ptfm_freq, lower: 0.0,   upper: 0.4, x0: 0.2,  units: rad/s}
objectives: [del_t, gen_speed_std]
constraints:
  - {name: overspeed_ratio, upper: 1.25}
load_cases:
  mean_winds: [12, 14, 16]
  seeds: 1
  duration: 300
  transient: 100
  dt: 0.05
hf:
  backend: reference
dfsm:
  build: {at: x0, fit: {margin: 0.01}}      # nominal design (the middle one)
ccd:
  plant_variable: column_spacing
  designs: [45.0, 51.75, 58.0]            # m; 51.75 is the VolturnUS-S
  weights: [[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]]
  normalization: reference                # objectives divided by their HF values at x0 (nominal)
  update:                                 # fewer, shorter HF runs for the other designs
    seeds: 1
    duration: 250
    prior_weight: 0.01
    fit: {margin: 0.01}
optimizer:
  # the first-order consistent trust region of examples/controller_mf.yaml for every weighted
  # problem; each Pareto point says whether its run converged or stopped on max_hf
  trust_region: {initial_radius: 0.25, fd_step: 0.05, radius_tol: 0.02, gtol: 0.001, noise: 0.002}
  max_hf: 30                 # distinct HF evaluations per weighted problem (x0 included)
  subproblem: {solver: batched, rounds: 3}   # few, large LF batches
