# Session 24 (one GPU, ~5 min of device time): what the deterministic GPU kernels cost in the peg
# train step, and whether two processes with them agree. Session 23's prepared script
# (gpu_next_determinism.sh) timed out on an H100 in every process (bench_train_step.py with its
# per-stage compiles needs > 270 s there), so this one times the whole step only, with the probe.
#  1. probe --calls 4 --no-rollout with VICJAX_GPU_DETERMINISTIC=0 (XLA's default kernels), then =1;
#  2. the probe again with =1 in a second process (sharing the first =1 process's compilation cache),
#     and the two =1 processes' saved state and metrics compared.
set -x
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
nvidia-smi --query-gpu=name --format=csv,noheader
P=benchmarks/results/probe_gpu_determinism.py
VICJAX_GPU_DETERMINISTIC=0 JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache0 timeout 170 python3 $P --calls 4 --no-rollout > $OUT/probe_det0.txt 2>&1; tail -1 $OUT/probe_det0.txt
for i in 1 2; do VICJAX_GPU_DETERMINISTIC=1 timeout 170 python3 $P --calls 4 --no-rollout --save $OUT/probe_det1_$i.npz > $OUT/probe_det1_$i.txt 2>&1; tail -1 $OUT/probe_det1_$i.txt; done
python3 - <<'PY'
import numpy as np, os
o = os.environ["OUT"]
try:
    a, b = np.load(f"{o}/probe_det1_1.npz"), np.load(f"{o}/probe_det1_2.npz")
    same = [k for k in a.files if np.array_equal(a[k], b[k], equal_nan=True)]
    print(f"across processes: {len(same)} of {len(a.files)} arrays bit-identical")
except Exception as e:
    print("comparison failed:", e)
PY
