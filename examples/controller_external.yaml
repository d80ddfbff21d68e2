# The paper's controller study with OpenFAST run elsewhere (an HPC cluster): HF backend
# `external`. Every HF point becomes an HF request (a bundle: manifest.json, the tuned
# DISCON.IN of the point, the wind and wave inputs per case); the study waits in
# `awaiting_hf` until its OpenFAST outputs are uploaded, then resumes. Answer the requests
# with `dfsm hf pull ID` / `dfsm hf push ID FILES...` (README: "Answering HF requests").
# The load cases are those of the reference OpenFAST runs (U12_S12001, U14_S14001,
# U16_S16001: 400 s, wind seeds 12001/14001/16001, wave seeds + 500000): each case of a
# request names the run it is (run_name).
#   dfsm serve   then   POST /v1/studies with this spec
name: controller_external
kind: controller
fidelity: high
variables:
  - {name: omega_pc,  lower: 0.1,   upper: 0.3, x0: 0.18, units: rad/s}
  - {name: zeta_pc,   lower: 0.6,   upper: 3.0, x0: 2.2,  units: "-"}
  - {name: Fl_Kp,     lower: -40.0, upper: 0.0, x0: -4.9, units: s}
  - {name: ptfm_freq, lower: 0.0,   upper: 0.4, x0: 0.2,  units: rad/s}
objectives: [del_t]
constraints:
  - {name: overspeed_ratio, upper: 1.25}
load_cases:
  mean_winds: [12, 14, 16]
  seeds: 1                   # 12001, 14001, 16001
  duration: 400              # s, the length of the reference runs
  transient: 100
  dt: 0.05
hf:
  backend: external
  version: openfast-5.0.0    # label of the uploaded results (part of every content key)
  # deck: path/to/IEA-15-240-RWT-UMaineSemi.fst   # optional: bundles then hold case decks
optimizer:
  method: COBYQA
  single: {max_evals: 20}
