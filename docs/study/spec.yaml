# the resolved sweep spec of config/sweeps/plug_pull_study.yaml (teleopd_version 0.1.0)
scenario: /work/main/config/scenarios/plug_pull.yaml
duration_s: 25.0
set:
  sim.autopilot.start: air_offboard
  console.actions: []
variants:
  baseline:
    mode: baseline
    set: {}
  proposed:
    mode: proposed
    set: {}
  rebase:
    mode: proposed
    set: {recovery.force_compensation: rebase}
parameters:
  sim.operator.reaction_time_s:
    range: [0.15, 0.6]
  sim.plug.withdrawal_force_n:
    range: [5.0, 25.0]
  sim.uam.mass_kg:
    range: [2.43, 2.97]
design: {kind: sobol, samples: 512, seed: 0}
