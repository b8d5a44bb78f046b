# Table II told, goal-relative, full protocol, runaway samples left out (--reject-outliers 10; session 20).
# XLA_FLAGS: pass FLAGS=... in the environment (the command-buffer flags if the probe showed a gain).
set -x
nvidia-smi --query-gpu=name --format=csv
XLA_FLAGS="${FLAGS:-}" timeout 575 python3 benchmarks/experiments.py --no-table1 --table2 --no-beyond --tell-controller \
  --goal-relative --action-weight 1e-4 --seeds 3 --trials 100 --reject-outliers 10 --workers 2 --out $OUT/t2_rej \
  > $OUT/t2_rej.log 2>&1
echo rc $?
cp $OUT/t2_rej/results.json $OUT/t2_rej_results.json 2>/dev/null
for d in $OUT/t2_rej/cells/*; do for f in $d/*; do cp "$f" "$OUT/$(basename "$d" | tr -c 'A-Za-z0-9_.\n-' '_')_$(basename "$f")"; done; done
find $OUT -maxdepth 3 | head -30
tail -30 $OUT/t2_rej.log
