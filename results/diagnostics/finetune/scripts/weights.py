"""AWR weights on P5's online episodes (pretrained policy, no updates) vs the offline data."""
import sys, importlib, numpy as np, torch
from _paths import REPO  # noqa: E402  (repository on sys.path)
torch.set_num_threads(1)
from interface.orbit.agent import OrbitAgent
from interface.orbit.data import TrajectoryTensors
from interface.orbit.experiments import collect_offline, make_user
from interface.rollout import rollout
P = importlib.import_module("interface.orbit.pretrain")
agent = OrbitAgent.load(REPO / "results/recorded_cpu/pretrained.pt")
cfg = agent.cfg
user = make_user("nav", "recorded", 5, session="default")
eps = rollout("nav", agent.as_interface(), user, 60, np.random.default_rng(1))
train_users = [make_user("nav", "recorded", p, session="offline") for p in [0, 1, 2, 3, 4, 6, 7]]
off = collect_offline("nav", train_users, 2, 50, 0)
from interface.dataset import TrajectoryDataset
for name, ds in [("offline", off), ("P5 online", TrajectoryDataset.from_episodes(eps, t_max=200))]:
    tt = TrajectoryTensors.from_dataset(ds, cfg)
    cond = P.value_conditioning(agent, tt, cfg)
    w = P.advantage_weights(agent, tt, cond, cfg)
    succ = tt.success[tt.flat_b]
    for lab, m in [("success", succ), ("failure", ~succ)]:
        if m.sum() == 0: continue
        ww = w[m]
        print(f"{name:10s} {lab:8s} steps {int(m.sum()):6d} mean w {ww.mean():.2f} median {ww.median():.2f} "
              f"p90 {ww.quantile(.9):.2f} frac>=100 {(ww>=99.9).float().mean():.3f} share of weight {float(ww.sum()/w.sum()):.2f}")
    print(name, "episode success", float(tt.success.float().mean()))
