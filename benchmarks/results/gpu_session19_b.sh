# Table II told, goal-relative, full protocol, with the physics' Newton cap at 8 (session 19).
# XLA_FLAGS: pass FLAGS=... in the environment (the command-buffer flags if the probe showed a gain).
# NAME / EXTRA: the output name and the experiment options beyond the protocol (default: t2_it8, the cap at 8).
NAME="${NAME:-t2_it8}"; EXTRA="${EXTRA:---solver-iterations 8}"
set -x
nvidia-smi --query-gpu=name --format=csv
XLA_FLAGS="${FLAGS:-}" timeout 575 python3 benchmarks/experiments.py --no-table1 --table2 --no-beyond --tell-controller \
  --goal-relative --action-weight 1e-4 --seeds 3 --trials 100 $EXTRA --workers 2 --out $OUT/$NAME \
  > $OUT/$NAME.log 2>&1
echo rc $?
cp $OUT/$NAME/results.json $OUT/${NAME}_results.json 2>/dev/null
for d in $OUT/$NAME/cells/*; do for f in $d/*; do cp "$f" "$OUT/$(basename "$d" | tr -c 'A-Za-z0-9_.\n-' '_')_$(basename "$f")"; done; done
find $OUT -maxdepth 3 | head -30
tail -30 $OUT/$NAME.log
