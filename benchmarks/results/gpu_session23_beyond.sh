# Beyond the paper in the full protocol on one GPU (session 23): gear trained on 5 conditions at once,
# told, goal-relative, --action-weight 1e-4, runaway samples left out (--reject-outliers 10),
# 3 seeds x 100 trials per offset (0 / 1 / 2 / 5 / 10 cm). Run from the repository root through the
# device tool, carrying .whl, after the install line that ../shared/tools/gpu-wheels.sh prints.
# NAME / EXTRA: the output name and the options beyond the protocol (an empty EXTRA means the default;
# EXTRA=" " runs without --reject-outliers); FLAGS: XLA_FLAGS; LIMIT: seconds (default 570).
NAME="${NAME:-beyond_rej}"; EXTRA="${EXTRA:---reject-outliers 10}"
NAME="$NAME" LIMIT="${LIMIT:-570}" bash "$(dirname "$0")/gpu_experiments.sh" --no-table1 --no-table2 --beyond \
  --tell-controller --goal-relative --action-weight 1e-4 --seeds 3 --trials 100 $EXTRA
