# Table II told, goal-relative, full protocol, with the physics' Newton cap at 8 (session 19).
# XLA_FLAGS: pass FLAGS=... in the environment (the command-buffer flags if the probe showed a gain).
# NAME / EXTRA: the output name and the experiment options beyond the protocol (default: t2_it8, the cap at 8).
NAME="${NAME:-t2_it8}"; EXTRA="${EXTRA:---solver-iterations 8}"
NAME="$NAME" LIMIT=575 bash "$(dirname "$0")/gpu_experiments.sh" --no-table1 --table2 --no-beyond --tell-controller \
  --goal-relative --action-weight 1e-4 --seeds 3 --trials 100 $EXTRA --workers 2
