set -x
nvidia-smi --query-gpu=name --format=csv
CB1="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
for F in "" "$CB1" "$CB1 --xla_gpu_graph_min_graph_size=1"; do
  XLA_FLAGS="$F" timeout 60 python3 benchmarks/probe_while_latency.py >> $OUT/probe.jsonl 2>>$OUT/probe.err || echo "FAIL $F" >> $OUT/probe.jsonl
done
if grep -q "FAIL $CB1" $OUT/probe.jsonl; then
  CB1="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE"
  XLA_FLAGS="$CB1" timeout 60 python3 benchmarks/probe_while_latency.py >> $OUT/probe.jsonl 2>>$OUT/probe.err || echo "FAIL $CB1" >> $OUT/probe.jsonl
fi
cat $OUT/probe.jsonl; tail -5 $OUT/probe.err
XLA_FLAGS="" timeout 170 python3 benchmarks/bench_train_step.py --env peg --reps 2 --out $OUT/ts_default.json > $OUT/ts_default.log 2>&1; tail -15 $OUT/ts_default.log
XLA_FLAGS="$CB1" timeout 170 python3 benchmarks/bench_train_step.py --env peg --reps 2 --out $OUT/ts_cb.json > $OUT/ts_cb.log 2>&1; tail -15 $OUT/ts_cb.log
# XLA_FLAGS="$CB1" timeout 160 python3 benchmarks/bench_mjx_profile.py --jobs gear:shipped:4,gear:mcp_it8:4,gear:mcp_it12:4 --stages '' --T 20 --repeats 3 --workers 3 --out $OUT/prof_cb.json > $OUT/prof_cb.log 2>&1; 
