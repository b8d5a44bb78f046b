# Run benchmarks/experiments.py on the GPU machine and gather what it wrote into $OUT (the device tool
# brings back $OUT only): the log, results.json and, with --workers, each worker's files.
# Used by gpu_session19_b.sh (Table II) and gpu_session23_beyond.sh (beyond the paper).
# Usage, from the repository root: NAME=DIR [FLAGS="XLA flags"] [LIMIT=seconds] bash gpu_experiments.sh OPTIONS...
# (OPTIONS go to experiments.py; --out is $OUT/$NAME.)
NAME="${NAME:?set NAME, the output folder under \$OUT}"
set -x
nvidia-smi --query-gpu=name --format=csv
XLA_FLAGS="${FLAGS:-}" timeout "${LIMIT:-575}" python3 benchmarks/experiments.py "$@" --out $OUT/$NAME \
  > $OUT/$NAME.log 2>&1
echo rc $?
cp $OUT/$NAME/results.json $OUT/${NAME}_results.json 2>/dev/null
for d in $OUT/$NAME/cells/*; do for f in $d/*; do cp "$f" "$OUT/$(basename "$d" | tr -c 'A-Za-z0-9_.\n-' '_')_$(basename "$f")"; done; done
find $OUT -maxdepth 3 | head -30
tail -30 $OUT/$NAME.log
