# The study of docs/study.md: does the proposed recovery keep its advantage over the baseline across the
# operator's reaction time, the plug's withdrawal force and a +-10 % mass error of the vehicle?
#   teleopd sweep config/sweeps/plug_pull_study.yaml --out study --workers 2
#   teleopd sweep-report study
# The issue's example keys exist under these exact names (sim.operator.reaction_time_s,
# sim.plug.withdrawal_force_n, sim.uam.mass_kg, recovery.force_compensation); the mass is a range here
# (2.7 kg +-10 %) instead of three values.
scenario: plug_pull
duration_s: 25                   # the bench starts in the air: releases at ~13-25 s (5-19.8 N; above, the simulated pull never releases), + T_e = 5 s of recovery (cut for releases after 20 s: docs/study.md)
set:                             # common to every run: the bench start in the air under teleopd
  sim.autopilot.start: air_offboard
  console.actions: []
variants:                        # each sample is flown once per variant (same parameters, same world seed)
  baseline: {mode: baseline}
  proposed: {mode: proposed}     # recovery.force_compensation: keep (the paper)
  rebase: {mode: proposed, set: {recovery.force_compensation: rebase}}
parameters:
  sim.operator.reaction_time_s: {range: [0.15, 0.6]}
  sim.plug.withdrawal_force_n: {range: [5.0, 25.0]}
  sim.uam.mass_kg: {range: [2.43, 2.97]}
design: {kind: sobol, samples: 512, seed: 0}
