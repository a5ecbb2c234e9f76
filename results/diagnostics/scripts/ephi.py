"""Train e_phi/d_psi alone; probe goal separation of e_phi(tau) every K steps."""
import sys, pickle, time, importlib, numpy as np, torch
from _paths import DIAG, nav_seed0  # noqa: E402  (repository on sys.path, cache folder)
torch.set_num_threads(1)
from interface.orbit.agent import OrbitAgent
from interface.orbit.config import make_config
from interface.orbit.data import TrajectoryTensors
P = importlib.import_module("interface.orbit.pretrain")
from interface.orbit import losses as L

lr = float(sys.argv[1]); steps = int(sys.argv[2]); tag = sys.argv[3]
extra = dict(a.split("=") for a in sys.argv[4:])
data = nav_seed0()
kw = {k: type(getattr(make_config("nav"), k))(v) for k, v in extra.items()}
cfg = make_config("nav", "orbit", "paper", lr=lr, encoder_steps=steps, **kw)
T = TrajectoryTensors.from_dataset(data, cfg)
goals = data.goals; train = np.arange(len(goals)) % 2 == 0; succ = data.success
torch.manual_seed(0); gen = torch.Generator().manual_seed(0)
agent = OrbitAgent(cfg)
params = list(agent.traj_encoder.parameters()) + list(agent.decoder.parameters())
opt = torch.optim.Adam(params, lr=cfg.lr)
sched = torch.optim.lr_scheduler.LambdaLR(opt, P.cosine(steps))
def probe():
    per = P.embed_trajectories(agent, T); full = P.full_embedding(per, T.lengths).numpy()
    cents = np.stack([full[train & (goals == g)].mean(0) for g in range(4)])
    pred = ((full[:, None] - cents[None]) ** 2).sum(-1).argmin(1)
    ok = pred == goals
    return ok[~train].mean(), ok[~train & succ].mean(), ok[~train & ~succ].mean(), cents
t0 = time.time(); agent.train(); acc_log = []
for step in range(steps + 1):
    if step % 1000 == 0:
        a, a_s, a_f, c = probe(); agent.train()
        print(f"{tag} step {step} t={time.time()-t0:.0f}s goal acc {a:.3f} succ {a_s:.3f} fail {a_f:.3f} cents {np.round(c,2).tolist()}", flush=True)
    if step == steps: break
    batch = T.subset(T.sample_trajectories(cfg.encoder_batch, gen))
    loss, logs, z, valid = P.encoder_loss(agent, batch, cfg, gen, cfg.use_nda)
    opt.zero_grad(); loss.backward(); opt.step(); sched.step()
    if step % 500 == 0:
        print(tag, step, {k: round(v, 3) for k, v in logs.items() if not k.startswith("_")}, flush=True)
torch.save(agent.state_dict(), f"{DIAG}/ephi_{tag}.pt")
