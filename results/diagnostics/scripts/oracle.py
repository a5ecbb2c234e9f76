"""Stages 2-3 with an oracle trajectory embedding (true goal position): is value+policy learning the bottleneck?"""
import sys, pickle, time, importlib, numpy as np, torch
from _paths import DIAG, nav_seed0  # noqa: E402  (repository on sys.path, cache folder)
torch.set_num_threads(1)
from interface.orbit.agent import OrbitAgent
from interface.orbit.config import make_config
from interface.orbit.data import TrajectoryTensors
from interface.orbit.experiments import evaluate_interface, make_user
from interface.users.intent import intended_velocity
from interface.domains.navigation import NAV_ACTIONS, GOALS
P = importlib.import_module("interface.orbit.pretrain")
vsteps = int(sys.argv[1]); psteps = int(sys.argv[2]); lr = float(sys.argv[3]); hsteps = int(sys.argv[4]); tag = sys.argv[5]
data = nav_seed0()
import os; cfg = make_config("nav", "orbit", "paper", beta2=float(os.environ.get("BETA2", 1/3)), lr=lr, value_steps=vsteps, policy_steps=psteps, history_encoder_steps=hsteps, log_every=10**9)
T = TrajectoryTensors.from_dataset(data, cfg)
torch.manual_seed(0); gen = torch.Generator().manual_seed(0)
agent = OrbitAgent(cfg)
table = torch.as_tensor(GOALS[data.goals] * 2, dtype=torch.float32)
cond = P.ValueConditioning("full", table, T.lengths)
log = P.JsonlLogger(None)
t0 = time.time()
import os
vpath = f"{DIAG}/oracle_values_{vsteps}.pt"
if os.path.exists(vpath):
    agent.load_state_dict(torch.load(vpath))
else:
    P.train_values(agent, T, cond, cfg, gen, log, vsteps, progress=False)
    torch.save(agent.state_dict(), vpath)
w = P.advantage_weights(agent, T, cond, cfg).numpy()
s = T.states[T.flat_b, T.flat_t].numpy(); g = data.goals[T.flat_b.numpy()]
iv = intended_velocity("nav", s, g); a = T.actions[T.flat_b, T.flat_t].numpy()
good = (iv @ NAV_ACTIONS.T)[np.arange(len(a)), a] > 0.3
print(tag, f"values {time.time()-t0:.0f}s weights good {w[good].mean():.3f} bad {w[~good].mean():.3f} pct {np.percentile(w,[5,50,95]).round(2)} frac good {good.mean():.3f}", flush=True)
P.train_policy(agent, T, torch.as_tensor(w), cfg, gen, log, progress=False)
agent.eval()
user = make_user("nav")
r = evaluate_interface("nav", agent.as_interface(), user, 300, 0)
agent.cfg.greedy = True
r2 = evaluate_interface("nav", agent.as_interface(), user, 300, 0)
print(tag, f"total {time.time()-t0:.0f}s sampled {r} greedy {r2}", flush=True)
