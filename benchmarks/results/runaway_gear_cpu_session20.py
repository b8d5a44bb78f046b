"""Session 20: a runaway training sample of a gear Table II run with the Newton cap at 8, read from the buffer.

Run first (this 2-core CPU): vicjax-train --task gear --policy nn --goal-relative --action-weight 1e-4 --seeds 2
  --iterations 10 --solver-iterations 8 --keep 12 --no-progress --no-plots --out /tmp/b/rw8
then: python benchmarks/results/runaway_gear_cpu_session20.py /tmp/b/rw8 CHECKPOINT SEED [ROW [T0 T1]]
(the .txt beside it: checkpoint 8 = after iteration 7, seed 1, row 11, steps 0-70). Prints, per buffered
rollout of that seed, the largest commanded wrench component, the first control step above 10 N and where the
tool-centre point ended; with ROW, that rollout's wrench, tool point and joint angles per control step."""
import json, sys
import vicjax  # noqa
import jax, numpy as np
from vicjax import jobs, run as R
from vicjax.run import _seed_keys, _init_keys
d0 = sys.argv[1]; it = int(sys.argv[2]); seed = int(sys.argv[3])
cfg = json.load(open(f"{d0}/config.json"))["config"]
job = jobs.job_from_config(cfg)
tmpl = jax.eval_shape(jax.vmap(job.init), _init_keys(_seed_keys(cfg["seed"], cfg["seeds"]), cfg["seeds"]))
ck = R.Checkpointer(f"{d0}/checkpoints", keep=10**6)
st, _ = ck.restore(tmpl, it)
U = np.asarray(st.buffer.u)[seed, 0]; X = np.asarray(st.buffer.x)[seed, 0]
print("buffer", U.shape, X.shape)
np.set_printoptions(precision=3, suppress=True, linewidth=200)
for r in range(U.shape[0]):
    nu = np.abs(U[r]).max(axis=1)
    tcp = X[r, :, 14:17]
    print(r, "max|u|", nu.max().round(1), "first t |u|>10:", int(np.argmax(nu > 10)) if (nu > 10).any() else "-", "tcp end", tcp[-1], "tcp max disp", np.abs(tcp - tcp[0]).max().round(3))
r = int(sys.argv[4]) if len(sys.argv) > 4 else None
if r is not None:
    tcp = X[r, :, 14:17]
    for t in range(int(sys.argv[5]) if len(sys.argv) > 5 else 0, int(sys.argv[6]) if len(sys.argv) > 6 else 30):
        print(t, "u", U[r, t], "tcp", tcp[t], "d|tcp| %.4f" % np.linalg.norm(tcp[t] - (tcp[t-1] if t else tcp[0])), "q", X[r, t, :7].round(3))
