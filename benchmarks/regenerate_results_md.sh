#!/usr/bin/env bash
# Regenerate benchmarks/RESULTS.md from the stored results files (newest sections first) and
# benchmarks/results_discussion.md. Run from the repository root: bash benchmarks/regenerate_results_md.sh [OUT.md]
# (tests/test_experiments.py checks that the committed RESULTS.md is what this writes).
# A title starting with '+' repeats the previous section's protocol with other seeds (pooled in the summary);
# one starting with '-' is a variant, an ablation or superseded (kept below, left out of the summary).
set -euo pipefail
r=benchmarks/results
python benchmarks/experiments.py --results-md "${1:-benchmarks/RESULTS.md}" --from \
  "Table I, ours (opspace) on peg trained as a residual on its scripted press-and-search strategy (--search twist, cost points plane, action weight 1e-4), the full protocol (3 seeds x 100 trials), this 2-core CPU (session 17, mujoco 4.2.0, AVX-512; the training seeds and evaluation trials of the H200 run below)=$r/table1_peg_opspace_cpu_session17_full_protocol_search.json" \
  "The same with the F/T-augmented state (ours, F/T-augmented), peg, this 2-core CPU (session 17; same seeds and trials)=$r/table1_peg_opspace-ft_cpu_session17_full_protocol_search.json" \
  "Table I, ours (opspace) on peg trained as a residual on its scripted press-and-search strategy (new in session 17: a 0.5 mm-pitch spiral held with 2 kN/m; --search twist, cost points plane, action weight 1e-4), the full protocol (3 seeds x 100 trials), one H200 (session 17; JAX 0.11.2, mujoco 4.2.0)=$r/table1_peg_opspace_h200_session17_full_protocol_search.json" \
  "-The peg strategy alone: the same settings with 0 iterations (the residual's initial controller is zero), the same evaluation trials (session 17)=$r/table1_peg_opspace_h200_session17_full_protocol_search_iteration0.json" \
  "Table I, ours (opspace) on mesh trained as a residual on the scripted press-and-search strategy with its jam relief (--search twist, cost points axis, action weight 1e-4), the full protocol (3 seeds x 100 trials), one H200 (session 17; JAX 0.11.2, mujoco 4.2.0, commit 7c20708)=$r/table1_mesh_opspace_h200_session17_full_protocol_search_jam.json" \
  "Table I, ours (opspace) on square, the same settings (--search twist, cost points axis, action weight 1e-4), the full protocol (3 seeds x 100 trials), one H200 (session 17)=$r/table1_square_opspace_h200_session17_full_protocol_search.json" \
  "Table I, ours (opspace) on peg and gear, the full protocol (3 seeds x 100 trials), action weight 1e-4, one H100 with every matmul at full float32 precision (session 17; JAX 0.11.2, mujoco 4.2.0, commit 7c20708; the training seeds and evaluation trials of the CPU runs below)=$r/table1_peg_gear_opspace_h100_session17_full_protocol_aw1e-4_fullprec.json" \
  "Table I, ours (opspace) on peg, the full protocol (3 seeds x 100 trials), action weight 1e-4, this 2-core CPU (session 16, mujoco 4.2.0, AVX-512; the training seeds and evaluation trials of the H100 run below)=$r/table1_peg_opspace_cpu_session16_full_protocol_aw1e-4.json" \
  "-The same peg training runs evaluated with each seed's best training iteration (--select best: highest sample success, then lowest sample cost; the same evaluation trials) (session 16)=$r/table1_peg_opspace_cpu_session16_full_protocol_aw1e-4_select_best.json" \
  "-The same on peg with 8 rollouts per iteration (--rollouts 8; paper: 4) (session 16)=$r/table1_peg_opspace_cpu_session16_full_protocol_aw1e-4_rollouts8.json" \
  "Table I, ours (opspace) on gear, the full protocol (3 seeds x 100 trials), action weight 1e-4, this 2-core CPU (session 16; run beside the 8-rollout peg run; the evaluation trials of the H100 run below)=$r/table1_gear_opspace_cpu_session16_full_protocol_aw1e-4.json" \
  "-Table I, ours (opspace) on peg and gear, the full protocol (3 seeds x 100 trials), action weight 1e-4, one H100 (session 16; JAX 0.11.2, mujoco 4.2.0; the physics ran with JAX's default TF32 matmuls on the GPU, fixed after this run in commit 0acea61 and not re-measured)=$r/table1_peg_gear_opspace_h100_session16_full_protocol_aw1e-4.json" \
  "Table I, ours (opspace) on mesh trained as a residual on the scripted press-and-search strategy with its jam relief (session 15: jam_moment 1 N m, jam_lift 2 N; --search twist, cost points axis, action weight 1e-4), this 2-core CPU (session 15, mujoco 4.2.0, AVX-512; 2 seeds x 50 trials, <= 10 iterations)=$r/table1_mesh_opspace_cpu_session15_search_jam.json" \
  "The same with the F/T-augmented state (ours, F/T-augmented), mesh (session 15)=$r/table1_mesh_opspace-ft_cpu_session15_search_jam.json" \
  "-The scripted strategy with the jam relief alone: the same settings with 0 iterations (the residual's initial controller is zero), the same evaluation trials (session 15)=$r/table1_mesh_opspace_cpu_session15_search_jam_iteration0.json" \
  "Table II, task gear, controller told, goal-relative controllers (--goal-relative), action weight 1e-4, this 2-core CPU (session 14; seeds 0-1, 2 seeds x 16 trials per offset, the first-layer ablation included)=$r/table2_gear_cpu_session14_told_goalrel_aw1e-4.json" \
  "+The same, seeds 2-3, the network and its iLQG controller (session 14; other evaluation trials than seeds 0-1)=$r/table2_gear_cpu_session14_told_goalrel_aw1e-4_seeds2-3.json" \
  "+The same, seeds 2-3, the first-layer ablation (session 15, mujoco 4.2.0, AVX-512 CPU; the evaluation trials of the session-14 seeds 2-3 run)=$r/table2_gear_cpu_session15_told_goalrel_aw1e-4_ablation_seeds2-3.json" \
  "Beyond the paper, task gear, 5 training conditions, controller told, goal-relative controllers, action weight 1e-4, this 2-core CPU (session 14; seeds 0-1, 2 seeds x 10 trials per offset)=$r/beyond_gear_cpu_session14_told_goalrel_aw1e-4.json" \
  "+The same, seeds 2-3 (session 15, mujoco 4.2.0, AVX-512 CPU; other evaluation trials than seeds 0-1)=$r/beyond_gear_cpu_session15_told_goalrel_aw1e-4_seeds2-3.json" \
  "Table II, task gear, controller not told (the paper's protocol), action weight 1e-4, this 2-core CPU (session 13; 2 seeds x 16 trials per offset, the first-layer ablation included)=$r/table2_gear_cpu_session13_aw1e-4.json" \
  "Table I, the baselines and ours with the F/T-augmented state on peg and gear with ours' cost settings there (action weight 1e-4, points plane), this 2-core CPU (session 13; 2 seeds x 50 trials, <= 10 iterations)=$r/table1_peg_gear_baselines_opspace-ft_cpu_session13_aw1e-4.json" \
  "Table I, the baselines on square and mesh (kinematics only, iLQG torque, iLQG torque F/T-augmented) with ours' cost settings there (cost points axis, action weight 1e-4), this 2-core CPU (session 13; 2 seeds x 50 trials, <= 10 iterations)=$r/table1_square_mesh_baselines_cpu_session13_aw1e-4_axis.json" \
  "Beyond the paper, task gear, 5 training conditions, controller told, action weight 1e-4, this 2-core CPU (session 12; seeds 0-1, 2 seeds x 10 trials per offset)=$r/beyond_gear_cpu_session12_told_aw1e-4.json" \
  "+The same, seeds 2-3 (session 12; the same evaluation trials as seeds 0-1)=$r/beyond_gear_cpu_session12_told_aw1e-4_seeds2-3.json" \
  "Table II, task gear, controller told (IK re-solved), action weight 1e-4, this 2-core CPU (session 12; 2 seeds x 16 trials per offset, the first-layer ablation included)=$r/table2_gear_cpu_session12_told_aw1e-4.json" \
  "+The same, seeds 2-3, the network and its iLQG controller (session 13; other evaluation trials than seeds 0-1)=$r/table2_gear_cpu_session13_told_aw1e-4_seeds2-3.json" \
  "Table I, ours (opspace) trained as a residual on the task's scripted press-and-search strategy (--search twist, beyond the paper) on square and mesh, cost points axis, action weight 1e-4, this 2-core CPU (session 11; 2 seeds x 50 trials, <= 10 iterations)=$r/table1_square_mesh_opspace_cpu_session11_search.json" \
  "-The same on peg and gear (session 11)=$r/table1_peg_gear_opspace_cpu_session11_search.json" \
  "The same with the F/T-augmented state (ours, F/T-augmented), square and mesh (session 11)=$r/table1_square_mesh_opspace-ft_cpu_session11_search.json" \
  "-The scripted press-and-search strategy alone: the same settings with 0 iterations (the residual's initial controller is zero), the same evaluation trials (session 11)=$r/table1_opspace_cpu_session11_search_iteration0.json" \
  "Table I, ours (opspace) on square with the action weight 1e-4, this 2-core CPU (session 10; 2 seeds x 50 trials, <= 10 iterations; the task has neither the preload nor the task-space loop)=$r/table1_square_opspace_cpu_session10_aw1e-4.json" \
  "Table I, ours (opspace) on mesh, same settings (session 10)=$r/table1_mesh_opspace_cpu_session10_aw1e-4.json" \
  "-Table I, ours (opspace) on peg with the action weight 1e-3 measured from the preload (CostConfig.action_ref init), this 2-core CPU (session 10; 2 seeds x 50 trials)=$r/table1_peg_opspace_cpu_session10_aw1e-3_init.json" \
  "-Table I, ours (opspace) on gear, same settings (session 10)=$r/table1_gear_opspace_cpu_session10_aw1e-3_init.json" \
  "Table I, ours (opspace) on peg and gear with the cost's action weight 1e-4, this 2-core CPU (session 8; 2 seeds x 50 trials, <= 10 iterations)=$r/table1_opspace_cpu_session8_aw1e-4.json" \
  "-Table I, ours (opspace) on peg and gear with the default action weight 1e-3, same code and run (session 8; 2 seeds x 50 trials)=$r/table1_opspace_cpu_session8_aw1e-3.json" \
  "Table I, task peg, this 2-core CPU (session 4; 2 seeds x 50 trials, <= 10 iterations)=$r/table1_peg_cpu_session4.json" \
  "Table I, task gear, this 2-core CPU (session 5; ours re-run with the gear's task-space loop; 2 seeds x 50 trials)=$r/table1_gear_cpu_session5.json" \
  "Table II, task gear, controller not told, this 2-core CPU (session 6; 2 seeds x 24 trials per offset)=$r/table2_gear_cpu_session6.json" \
  "Table II, task gear, controller told (IK re-solved), this 2-core CPU (session 6; 2 seeds x 16 trials per offset)=$r/table2_gear_cpu_session6_told.json" \
  "Beyond the paper, task gear, 5 training conditions, controller told, this 2-core CPU (session 7; 2 seeds x 16 trials per offset)=$r/beyond_gear_cpu_session7_told.json" \
  "-Table I, task gear, session 4 (diagonal joint loop; superseded by session 5)=$r/table1_gear_cpu_session4.json" \
  "-Before the preload: task peg (session 3)=$r/table1_peg_cpu_session3.json" \
  "-Before the preload: task gear (session 4)=$r/table1_gear_cpu_session4_nopreload.json"
