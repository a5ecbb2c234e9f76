import sys, pickle, importlib, numpy as np, torch
from _paths import DIAG, nav_seed0  # noqa: E402  (repository on sys.path, cache folder)
from interface.orbit.agent import OrbitAgent
from interface.orbit.config import make_config
from interface.orbit.data import TrajectoryTensors
P = importlib.import_module("interface.orbit.pretrain")
data = nav_seed0()
cfg = make_config("nav"); agent = OrbitAgent(cfg); agent.load_state_dict(torch.load(sys.argv[1]))
T = TrajectoryTensors.from_dataset(data, cfg)
per = P.embed_trajectories(agent, T); full = P.full_embedding(per, T.lengths).numpy()
g = data.goals; succ = data.success; tr = np.arange(len(g)) % 2 == 0
d = ((full[~tr][:, None] - full[tr][None]) ** 2).sum(-1)
nn = np.argsort(d, 1)[:, :10]
pred = np.array([np.bincount(g[tr][r], minlength=4).argmax() for r in nn])
ok = pred == g[~tr]
print("knn10 acc", ok.mean(), "succ", ok[succ[~tr]].mean(), "fail", ok[~succ[~tr]].mean())
for k in range(4):
    m = (g == k) & succ
    print(k, "succ mean", full[m].mean(0).round(2), "std", full[m].std(0).round(2), "| fail mean", full[(g==k)&~succ].mean(0).round(2))
