# Prepared in session 22 (no device time then) for the next GPU session: the `peg` train step
# (issue #5, <= 2 s wanted, 3.90 s on an H100 in session 16) with and without CUDA-graph
# conditionals / while loops, one process each. The step compiles in ~100 s on an H100 plus the
# rollouts' warm-up, so each process gets 280 s (session 20's 118 s were not enough).
# Run from the repository root through the device tool, carrying .whl, after the install line
# that ../shared/tools/gpu-wheels.sh prints.
set -x
nvidia-smi --query-gpu=name --format=csv,noheader
CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
XLA_FLAGS="" timeout 285 python3 benchmarks/bench_train_step.py --env peg --reps 2 --out $OUT/ts_default.json > $OUT/ts_default.log 2>&1; tail -15 $OUT/ts_default.log
XLA_FLAGS="$CB" timeout 285 python3 benchmarks/bench_train_step.py --env peg --reps 2 --out $OUT/ts_cb.json > $OUT/ts_cb.log 2>&1; tail -15 $OUT/ts_cb.log
