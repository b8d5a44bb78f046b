#!/usr/bin/env bash
# Write benchmarks/RESULTS.md from the stored runs in benchmarks/results/ (no training: it only reads them).
#   bash benchmarks/regenerate_results_md.sh [OUT.md]      (from the repository root)
# Each TITLE=FILE is one section, in this order. A title starting with '+' is the previous section's
# protocol with other seeds (pooled with it in the summary); one starting with '-' is a variant or an
# ablation (kept in the document, left out of the summary). Every other section feeds the summary,
# which shows, per cell, the first section that measured it.
set -euo pipefail
r=benchmarks/results
python benchmarks/experiments.py --results-md "${1:-benchmarks/RESULTS.md}" \
  --from \
  "Table I, ours on peg and gear without a search (the paper's learner), action weight 1e-4, 3 seeds x 100 trials, one H100=$r/table1_peg_gear_opspace_full_h100.json" \
  "Table I, ours on square and mesh without a search (the paper's learner) under the paper's reset protocol (--protocol paper: the work piece within 3 deg of where it was assembled), action weight 1e-4, default cost points, 3 seeds x 100 trials, one H100=$r/table1_square_mesh_opspace_paper_protocol_full_h100.json" \
  "Table I, ours with the F/T-augmented state on square and mesh without a search (the paper's learner) under the paper's reset protocol, action weight 1e-4, default cost points, 3 seeds x 100 trials, one H100=$r/table1_square_mesh_opspace-ft_paper_protocol_full_h100.json" \
  "Table I, ours with the F/T-augmented state on peg without a search (the paper's learner), action weight 1e-4, 3 seeds x 100 trials, one H200=$r/table1_peg_opspace-ft_full_h200.json" \
  "Table I on peg and gear: kinematics only, iLQG on joint torques (plain and F/T-augmented state), and ours with the F/T-augmented state on gear (no search), action weight 1e-4, 3 seeds x 100 trials, one H200=$r/table1_peg_gear_baselines_opspace-ft_full_h200.json" \
  "Table I on square under the paper's reset protocol: kinematics only, 3 seeds x 100 trials, 2-core CPU=$r/table1_square_kinematic_paper_protocol_full_cpu.json" \
  "Table I on square and mesh under the paper's reset protocol: kinematics only and iLQG on joint torques (plain and F/T-augmented state, the first controller pressing with the tasks' 5 N preload), action weight 1e-4, 2 seeds x 50 trials, 2-core CPU=$r/table1_square_mesh_baselines_paper_protocol_cpu.json" \
  "Table II, gear, controller told, goal-relative controllers (--goal-relative), action weight 1e-4, runaway training samples left out (--reject-outliers 10), 3 seeds x 100 trials per offset, one H100=$r/table2_gear_told_goalrel_reject10_full_h100.json" \
  "Table II, gear, controller told, controllers on the absolute state, action weight 1e-4, seeds 0-1 x 16 trials per offset, 2-core CPU=$r/table2_gear_told_seeds0-1_cpu.json" \
  "+The same, seeds 2-3, the network and its iLQG controller, 2-core CPU=$r/table2_gear_told_seeds2-3_cpu.json" \
  "Table II, gear, controller not told (the paper's protocol), action weight 1e-4, 2 seeds x 16 trials per offset, 2-core CPU=$r/table2_gear_not_told_cpu.json" \
  "Beyond the paper, gear trained on 5 base positions at once, controller told, goal-relative controllers, action weight 1e-4, --reject-outliers 10, 3 seeds x 100 trials per offset, one H100=$r/beyond_gear_told_goalrel_reject10_full_h100.json" \
  "Beyond the paper, gear trained on 5 base positions at once, controller told, controllers on the absolute state, action weight 1e-4, seeds 0-1 x 10 trials per offset, 2-core CPU=$r/beyond_gear_told_seeds0-1_cpu.json" \
  "+The same, seeds 2-3, 2-core CPU=$r/beyond_gear_told_seeds2-3_cpu.json" \
  "-Beyond the paper, ours on peg: the scripted spiral search under a learned residual (--search twist), action weight 1e-4, 3 seeds x 100 trials, one H200=$r/table1_peg_opspace_search_full_h200.json" \
  "-Beyond the paper, ours on square: the scripted yaw search under a learned residual (--search twist), unknown-angle protocol, cost points axis, action weight 1e-4, 3 seeds x 100 trials, one H200=$r/table1_square_opspace_search_full_h200.json" \
  "-Beyond the paper, ours on mesh: the scripted yaw search with its jam relief under a learned residual (--search twist), unknown-angle protocol, cost points axis, action weight 1e-4, 3 seeds x 100 trials, one H200=$r/table1_mesh_opspace_search_full_h200.json" \
  "-Beyond the paper, ours with the F/T-augmented state on peg, --search twist, action weight 1e-4, 3 seeds x 100 trials, 2-core CPU=$r/table1_peg_opspace-ft_search_full_cpu.json" \
  "-Variant: on square and mesh, unknown-angle protocol: iLQG on joint torques (plain and F/T-augmented state) with no contact preload in the first controller (TaskSpec.init_wrench empty), and ours with the F/T-augmented state and --search twist, cost points axis, action weight 1e-4, 3 seeds x 100 trials, one H200=$r/table1_square_mesh_baselines_opspace-ft_search_full_h200.json" \
  "-Variant: kinematics only on square and mesh under the unknown-angle protocol, 3 seeds x 100 trials, one H200=$r/table1_square_mesh_kinematic_full_h200.json" \
  "-Variant: ours on square and mesh without a search under the unknown-angle protocol (the work piece at any orientation / tooth phase), action weight 1e-4, default cost points, 3 seeds x 100 trials, one H100=$r/table1_square_mesh_opspace_unknown_angle_full_h100.json" \
  "-Variant: the peg cell of the spiral-search section above on the 2-core CPU (the same seeds and evaluation trials)=$r/table1_peg_opspace_search_full_cpu.json" \
  "-Variant: the peg spiral search alone, --search twist with 0 iterations (the residual stays zero), 3 seeds x 100 trials, one H200=$r/table1_peg_opspace_search_iteration0_full_h200.json" \
  "-Variant: the mesh yaw search with its jam relief alone, 0 iterations, cost points axis, 2 seeds x 50 trials, 2-core CPU=$r/table1_mesh_opspace_search_iteration0_cpu.json" \
  "-Variant: the scripted strategies alone, 0 iterations, cost points axis, 2 seeds x 50 trials, 2-core CPU (square's is the yaw search of the sections above; the peg and mesh strategies of this run lack the spiral and the jam relief)=$r/table1_opspace_search_iteration0_cpu.json" \
  "-Variant: ours on peg and gear without a search, action weight 1e-4, 2 seeds x 50 trials, 2-core CPU (MuJoCo 4.1)=$r/table1_peg_gear_opspace_aw1e-4_cpu.json" \
  "-Variant: the same with the default action weight 1e-3 (the same seeds and evaluation trials)=$r/table1_peg_gear_opspace_aw1e-3_cpu.json" \
  "-Variant: Table II told, goal-relative, without --reject-outliers, 3 seeds x 100 trials per offset, one H200 with XLA's default (not run-to-run reproducible) GPU kernels=$r/table2_gear_told_goalrel_full_h200.json" \
  "-Variant: Table II told, goal-relative, --reject-outliers 10, evaluated out to 10 cm, the network and its iLQG controller, seeds 0-1 x 16 trials per offset, 2-core CPU (the single-position counterpart of the beyond-the-paper runs)=$r/table2_gear_told_goalrel_reject10_10cm_cpu.json" \
  "-Variant: beyond the paper as in the goal-relative section above, without --reject-outliers (the same seeds and evaluation trials, one H100)=$r/beyond_gear_told_goalrel_full_h100.json" \
  "-Variant: the whole paper in one command on MuJoCo's native physics (experiments.py --physics native --no-beyond --workers 14): Table I and Table II at the default cost (action weight 1e-3; the sections above use 1e-4), 3 seeds x 100 trials, one H200 machine with the physics on its 16 host CPUs, 512 s in all=$r/paper_native_full_h200.json"
