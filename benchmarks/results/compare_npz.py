"""Do two saved probe runs agree bit for bit? (session 25)

    python benchmarks/results/compare_npz.py A.npz B.npz

For two files written by ``probe_gpu_determinism.py --chain N --save FILE.npz`` (arrays ``m{it}_{i}``:
iteration ``it``'s metrics; ``s_{i}``: the last state): prints how many arrays differ, which
iterations' metrics differ, and whether the final state does. Exit status 0 only when every array is
identical (NaN equal to NaN) and both files hold the same arrays.
"""
import sys

import numpy as np

if len(sys.argv) != 3:
    sys.exit(__doc__)
a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
if set(a.files) != set(b.files):
    sys.exit(f"the files hold different arrays: only in A {sorted(set(a.files) - set(b.files))[:5]}, "
             f"only in B {sorted(set(b.files) - set(a.files))[:5]} (were both made with the same --chain?)")
diff = [k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)]
its = sorted({int(k[1:].split("_")[0]) for k in diff if k.startswith("m")})
print(f"{len(a.files)} arrays, {len(diff)} differ; iterations with differing metrics: {its}; "
      f"final state differs: {any(k.startswith('s_') for k in diff)}")
sys.exit(1 if diff else 0)
