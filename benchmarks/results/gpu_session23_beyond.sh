# Beyond the paper in the full protocol on one GPU (session 23): gear trained on 5 conditions at once,
# told, goal-relative, --action-weight 1e-4, runaway samples left out (--reject-outliers 10),
# 3 seeds x 100 trials per offset (0 / 1 / 2 / 5 / 10 cm). Run from the repository root through the
# device tool, carrying .whl, after the install line that ../shared/tools/gpu-wheels.sh prints.
NAME="${NAME:-beyond_rej}"; EXTRA="${EXTRA:---reject-outliers 10}"
set -x
nvidia-smi --query-gpu=name --format=csv
XLA_FLAGS="${FLAGS:-}" timeout "${LIMIT:-570}" python3 benchmarks/experiments.py --no-table1 --no-table2 --beyond \
  --tell-controller --goal-relative --action-weight 1e-4 --seeds 3 --trials 100 $EXTRA --out $OUT/$NAME \
  > $OUT/$NAME.log 2>&1
echo rc $?
cp $OUT/$NAME/results.json $OUT/${NAME}_results.json 2>/dev/null
for d in $OUT/$NAME/cells/*; do for f in $d/*; do cp "$f" "$OUT/$(basename "$d" | tr -c 'A-Za-z0-9_.\n-' '_')_$(basename "$f")"; done; done
find $OUT -maxdepth 3 | head -30
tail -30 $OUT/$NAME.log
