"""Upper bound: can e_eta (product of Gaussians over a 30-step window) infer the goal? Supervised."""
import sys, pickle, time, numpy as np, torch
from _paths import DIAG, nav_seed0  # noqa: E402  (repository on sys.path, cache folder)
torch.set_num_threads(1)
from interface.orbit.config import make_config
from interface.orbit.data import TrajectoryTensors
from interface.orbit.networks import HistoryEncoder
steps = int(sys.argv[1]); lr = float(sys.argv[2])
data = nav_seed0()
cfg = make_config("nav")
T = TrajectoryTensors.from_dataset(data, cfg)
goals = torch.as_tensor(data.goals)
torch.manual_seed(0); gen = torch.Generator().manual_seed(0)
enc = HistoryEncoder(cfg); head = torch.nn.Linear(2, 4)
opt = torch.optim.Adam(list(enc.parameters()) + list(head.parameters()), lr=lr)
trainb = (T.flat_b % 2 == 0)
tr_idx = torch.nonzero(trainb).squeeze(1); te_idx = torch.nonzero(~trainb).squeeze(1)
for step in range(steps + 1):
    if step % 1000 == 0:
        with torch.no_grad():
            i = te_idx[torch.randperm(len(te_idx), generator=gen)[:20000]]
            b, t = T.flat_b[i], T.flat_t[i]
            mu, _ = enc(*T.windows(b, t, cfg.history_window))
            ok = (head(mu).argmax(1) == goals[b]).float()
            out = [f"[{lo},{hi}):{ok[(t>=lo)&(t<hi)].mean():.3f}" for lo, hi in ((0,3),(3,10),(10,30),(30,200))]
            print(step, "acc", f"{ok.mean():.3f}", *out, flush=True)
    i = tr_idx[torch.randint(0, len(tr_idx), (256,), generator=gen)]
    b, t = T.flat_b[i], T.flat_t[i]
    mu, std = enc(*T.windows(b, t, cfg.history_window))
    loss = torch.nn.functional.cross_entropy(head(mu), goals[b])
    opt.zero_grad(); loss.backward(); opt.step()
