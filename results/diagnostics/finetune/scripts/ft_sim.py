"""Fine-tuning with a *new simulated user* (projection seed P) from the nav cpu-scale ORBIT
checkpoint of seed 0 (pretrained on simulated user 0's data). usage: ft_sim.py TAG P [k=v ...]"""
import sys, json, time, dataclasses, numpy as np, torch
from _paths import REPO  # noqa: E402  (repository on sys.path)
torch.set_num_threads(1)
from interface.orbit.agent import OrbitAgent
from interface.orbit.finetune import FineTuner
from interface.orbit.experiments import collect_offline, make_user, run_online, evaluate_interface, evaluate_directional
tag, p = sys.argv[1], int(sys.argv[2])
agent = OrbitAgent.load(REPO / "results/ablation_cpu/ckpt/orbit_seed0.pt")
kw = {}
for a in sys.argv[3:]:
    k, v = a.split("="); kw[k] = type(getattr(agent.cfg, k))(v)
cfg = dataclasses.replace(agent.cfg, **kw)
data = collect_offline("nav", [make_user("nav", "simulated", 0)], 10, 100, 0)
user = make_user("nav", "simulated", p)
t0 = time.time()
pre = evaluate_interface("nav", agent.as_interface(), user, 500, 0)["success_rate"]
di = evaluate_directional("nav", user, 500, 0)["success_rate"]
tuner = FineTuner(agent, data, cfg, seed=0)
curve = run_online(agent, tuner, "nav", user, 200, 0, progress=False)
tuned = evaluate_interface("nav", tuner.agent.as_interface(), user, 500, 0)["success_rate"]
succ = [c["success"] for c in curve]
print(json.dumps({"tag": tag, "user": p, "kw": kw, "directional": di, "pretrained": pre,
                  "quarters": [float(np.mean(succ[i:i+50])) for i in range(0, 200, 50)],
                  "tuned_eval": tuned, "wall_s": round(time.time() - t0)}), flush=True)
