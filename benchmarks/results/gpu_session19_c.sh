# The while-loop probe alone (session 19, little device time left): default flags vs CUDA-graph conditionals.
nvidia-smi --query-gpu=name --format=csv,noheader
for F in "" "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"; do
  XLA_FLAGS="$F" timeout 60 python3 benchmarks/probe_while_latency.py 2>>$OUT/probe.err | tee -a $OUT/probe.jsonl || echo "FAIL $F" | tee -a $OUT/probe.jsonl
done
tail -3 $OUT/probe.err
