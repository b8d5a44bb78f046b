import sys, numpy as np
a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
diff = [k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)]
its = sorted({int(k[1:].split("_")[0]) for k in diff if k.startswith("m")})
print(f"{len(a.files)} arrays, {len(diff)} differ; iterations with differing metrics: {its}; final state differs: {any(k.startswith('s_') for k in diff)}")
