# Prepared in session 23 for the next GPU session (~9 min of device time): what the deterministic GPU
# kernels (vicjax's default since commit f501ab9) cost in the peg train step, and whether they make two
# processes agree. Run from the repository root through the device tool, carrying .whl, after the
# install line that ../shared/tools/gpu-wheels.sh prints.
#  1. bench_train_step.py --env peg with VICJAX_GPU_DETERMINISTIC=0 (XLA's default kernels) and =1;
#  2. the probe (one train step twice in one process, then the rollout twice) in two processes with
#     the flag, and their metrics compared across the processes.
set -x
nvidia-smi --query-gpu=name --format=csv,noheader
P=benchmarks/results/probe_gpu_determinism.py
VICJAX_GPU_DETERMINISTIC=0 timeout 150 python3 benchmarks/bench_train_step.py --env peg --reps 3 --out $OUT/ts_nondet.json > $OUT/ts_nondet.log 2>&1; tail -3 $OUT/ts_nondet.log
VICJAX_GPU_DETERMINISTIC=1 timeout 150 python3 benchmarks/bench_train_step.py --env peg --reps 3 --out $OUT/ts_det.json > $OUT/ts_det.log 2>&1; tail -3 $OUT/ts_det.log
for i in 1 2; do VICJAX_GPU_DETERMINISTIC=1 timeout 110 python3 $P --save $OUT/probe_det_$i.npz > $OUT/probe_det_$i.txt 2>&1; tail -1 $OUT/probe_det_$i.txt; done
python3 - <<'PY'
import numpy as np, os
o = os.environ["OUT"]
try:
    a, b = np.load(f"{o}/probe_det_1.npz"), np.load(f"{o}/probe_det_2.npz")
    same = [k for k in a.files if np.array_equal(a[k], b[k], equal_nan=True)]
    print(f"across processes: {len(same)} of {len(a.files)} arrays bit-identical")
except Exception as e:
    print("comparison failed:", e)
PY
