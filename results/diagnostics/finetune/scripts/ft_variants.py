"""Fine-tuning variants on the recorded-gaze setup (participant 5, pretrained on 0-4,6,7).

usage: ft_variants.py TAG n m [cfg overrides k=v ...]
Loads results/recorded_cpu/pretrained.pt, rebuilds the same offline data, runs 200 online
episodes with FineTuner(n, m), evaluates the tuned policy on 500 episodes.
"""
import sys, json, time, dataclasses, numpy as np, torch
from _paths import REPO  # noqa: E402  (repository on sys.path)
torch.set_num_threads(1)
from interface.orbit.agent import OrbitAgent
from interface.orbit.finetune import FineTuner
from interface.orbit.experiments import collect_offline, make_user, run_online, evaluate_interface
import os
tag, n, m = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
seed = int(os.environ.get("SEED", 0))
agent = OrbitAgent.load(REPO / "results/recorded_cpu/pretrained.pt")
kw = {}
for a in sys.argv[4:]:
    k, v = a.split("="); kw[k] = type(getattr(agent.cfg, k))(v)
cfg = dataclasses.replace(agent.cfg, **kw)
train_users = [make_user("nav", "recorded", p, session="offline") for p in [0, 1, 2, 3, 4, 6, 7]]
data = collect_offline("nav", train_users, 12, 100, 0)
user = make_user("nav", "recorded", 5, session="default")
t0 = time.time()
tuner = FineTuner(agent, data, cfg, seed=seed)
curve = run_online(agent, tuner, "nav", user, 200, seed, steps_fn=lambda L: (n, m), progress=False)
tuned = evaluate_interface("nav", tuner.agent.as_interface(), user, 500, 0)
succ = [c["success"] for c in curve]
print(json.dumps({"tag": tag, "seed": seed, "n": n, "m": m, "kw": kw, "first50": np.mean(succ[:50]), "last50": np.mean(succ[-50:]),
                  "quarters": [float(np.mean(succ[i:i+50])) for i in range(0, 200, 50)],
                  "tuned_eval": tuned["success_rate"], "wall_s": round(time.time() - t0)}), flush=True)
