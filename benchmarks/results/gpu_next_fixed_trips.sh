# Prepared in session 24 for the next GPU session: does MJX's Newton solver with a fixed trip count
# (MJXEnv.solver_fixed_trips, vicjax/_newton.py) make the latency-bound batch-4 physics step, and so the
# peg train step (issue #5: 3.65 s on an H100 with XLA's default kernels, target <= 2 s), faster?
# Run from the repository root through the device tool, carrying .whl, after the install line that
# ../shared/tools/gpu-wheels.sh prints (delete any second, older mujoco set from .whl first).
# PART=1 (~8 min): the batch-4 physics step both ways (bench_mjx_profile.py, peg and gear, contact and
#   free starts, T = 20), then the train step both ways with --no-stages (bench_train_step.py).
# PART=2 (~6 min): the train step with the trips unrolled, with fixed trips and XLA's command buffers for
#   while loops (a loop with a known trip count can be captured whole), and with XLA's default kernels.
# Every figure is printed as it is measured (stderr of each log), so a cut-off part still reports.
set -x
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader
TS="timeout 280 python3 benchmarks/bench_train_step.py --env peg --no-stages --reps 3"
if [ "${PART:-1}" = 1 ]; then
  timeout 290 python3 benchmarks/bench_mjx_profile.py --jobs peg:shipped:4,peg:shipped_fixed:4,peg:shipped_unrolled:4,gear:shipped:4,gear:shipped_fixed:4 \
    --stages "" --T 20 --out $OUT/profile_fixed.json > $OUT/profile_fixed.log 2>&1; tail -12 $OUT/profile_fixed.log
  $TS --out $OUT/ts_stock.json > $OUT/ts_stock.log 2>&1; tail -4 $OUT/ts_stock.log
  $TS --solver-fixed-trips --out $OUT/ts_fixed.json > $OUT/ts_fixed.log 2>&1; tail -4 $OUT/ts_fixed.log
else
  $TS --solver-fixed-trips unrolled --out $OUT/ts_unrolled.json > $OUT/ts_unrolled.log 2>&1; tail -4 $OUT/ts_unrolled.log
  XLA_FLAGS="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" $TS --solver-fixed-trips --out $OUT/ts_fixed_cb.json \
    > $OUT/ts_fixed_cb.log 2>&1; tail -4 $OUT/ts_fixed_cb.log
  VICJAX_GPU_DETERMINISTIC=0 $TS --solver-fixed-trips --out $OUT/ts_fixed_nondet.json > $OUT/ts_fixed_nondet.log 2>&1
  tail -4 $OUT/ts_fixed_nondet.log
fi
