"""Magnitudes of the fine-tuning encoder loss terms on P5 (recorded setup), first updates."""
import sys, numpy as np, torch
from _paths import REPO  # noqa: E402  (repository on sys.path)
torch.set_num_threads(1)
from interface.orbit.agent import OrbitAgent
from interface.orbit.finetune import FineTuner
from interface.orbit.experiments import collect_offline, make_user
from interface.rollout import rollout
agent = OrbitAgent.load(REPO / "results/recorded_cpu/pretrained.pt")
train_users = [make_user("nav", "recorded", p, session="offline") for p in [0, 1, 2, 3, 4, 6, 7]]
data = collect_offline("nav", train_users, 12, 100, 0)
user = make_user("nav", "recorded", 5, session="default")
ft = FineTuner(agent, data, seed=0)
eps = rollout("nav", agent.as_interface(), user, 10, np.random.default_rng(1))
for ep in eps:
    logs = ft.update(ep)
    print({k: round(v, 4) for k, v in logs.items() if k in ("encoder_loss", "rpe_pos", "rpe_neg", "rpe_nda_pos", "vib", "trust_region", "mean_weight")}, ep.success)
with torch.no_grad():
    b = data.episode(0)
