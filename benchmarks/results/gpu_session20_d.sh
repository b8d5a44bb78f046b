# Table II told, goal-relative, full protocol, runaway samples left out (--reject-outliers 10; session 20).
NAME=t2_rej EXTRA="--reject-outliers 10" bash "$(dirname "$0")/gpu_session19_b.sh"
