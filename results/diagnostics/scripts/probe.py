"""Diagnostics for an ORBIT nav checkpoint: does e_phi / e_eta encode the goal, do weights favour correct actions."""
import sys, pickle, numpy as np, torch
from pathlib import Path
from _paths import DIAG, nav_seed0  # noqa: E402  (repository on sys.path, cache folder)
from interface.orbit.agent import OrbitAgent
from interface.orbit.data import TrajectoryTensors
import importlib; P = importlib.import_module("interface.orbit.pretrain")
from interface.orbit.experiments import collect_offline, make_user
from interface.users.intent import intended_velocity
from interface.domains.navigation import NAV_ACTIONS

cache = DIAG / "nav_seed0.pkl"
if cache.exists():
    data = pickle.loads(cache.read_bytes())
else:
    data = collect_offline("nav", [make_user("nav")], 10, 100, 0)
    cache.write_bytes(pickle.dumps(data))

def centroid_acc(emb, goals, train):
    cents = np.stack([emb[train & (goals == g)].mean(0) for g in range(4)])
    d = ((emb[:, None] - cents[None]) ** 2).sum(-1)
    return float((d.argmin(1) == goals)[~train].mean()), cents

def main(ck):
    agent = OrbitAgent.load(ck); cfg = agent.cfg
    T = TrajectoryTensors.from_dataset(data, cfg)
    goals = data.goals; n = len(goals)
    train = np.arange(n) % 2 == 0
    succ = data.success.astype(bool)
    print(ck, cfg.variant)
    if hasattr(agent, "traj_encoder"):
        per = P.embed_trajectories(agent, T)
        full = P.full_embedding(per, T.lengths).numpy()
        acc, cents = centroid_acc(full, goals, train)
        print(f" e_phi(tau) goal acc {acc:.3f}; succ {centroid_acc(full, goals, train)[0]:.3f}")
        print("  centroids", np.round(cents, 2).tolist())
        for sflag in (True, False):
            m = succ == sflag
            cents2 = cents
            d = ((full[:, None] - cents2[None]) ** 2).sum(-1)
            print(f"  success={sflag}: acc {((d.argmin(1) == goals)[m & ~train]).mean():.3f} n={m.sum()}")
    # correct action per step
    s = T.states[T.flat_b, T.flat_t].numpy()
    g = goals[T.flat_b.numpy()]
    iv = intended_velocity("nav", s, g)
    correct = (iv @ NAV_ACTIONS.T).argmax(1)
    a = T.actions[T.flat_b, T.flat_t].numpy()
    isc = a == correct
    print(f" behaviour actions correct: {isc.mean():.3f}")
    if hasattr(agent, "q"):
        cond = P.value_conditioning(agent, T, cfg)
        w = P.advantage_weights(agent, T, cond, cfg).numpy()
        good = (iv @ NAV_ACTIONS.T)[np.arange(len(a)), a] > 0.3
        print(f" weights: good {w[good].mean():.3f} bad {w[~good].mean():.3f}; pct {np.percentile(w,[5,50,95]).round(2)}")
        for sflag in (True, False):
            m = data.success[T.flat_b.numpy()] == sflag
            print(f"   success={sflag}: good {w[good&m].mean():.3f} bad {w[~good&m].mean():.3f}")
        with torch.no_grad():
            c, _ = cond(T.flat_b, T.flat_t)
            q1, q2 = agent.q(torch.as_tensor(s), c)
            qa = torch.minimum(q1, q2).numpy()
        print(f" argmax Q == correct: {(qa.argmax(1) == correct).mean():.3f}; Q spread mean {(qa.max(1)-qa.min(1)).mean():.2f}")
    if hasattr(agent, "hist_encoder"):
        he = P.history_embeddings(agent, T, cfg).numpy()
        tt = T.flat_t.numpy()
        trs = train[T.flat_b.numpy()]
        cents = np.stack([he[trs & (g == k)].mean(0) for k in range(4)])
        pred = ((he[:, None] - cents[None]) ** 2).sum(-1).argmin(1)
        for lo, hi in ((0, 3), (3, 10), (10, 30), (30, 200)):
            m = (tt >= lo) & (tt < hi) & ~trs
            print(f"  e_eta goal acc t in [{lo},{hi}): {(pred == g)[m].mean():.3f}")
        print("  e_eta centroids", np.round(cents, 2).tolist(), "spread std", he.std(0).round(2))
        with torch.no_grad():
            logits = agent.policy(torch.as_tensor(s), torch.as_tensor(he)).numpy()
        print(f" policy argmax == correct: {(logits.argmax(1) == correct).mean():.3f}; == behaviour {(logits.argmax(1)==a).mean():.3f}")
        # policy given oracle: centroid of true goal
        with torch.no_grad():
            lo2 = agent.policy(torch.as_tensor(s), torch.as_tensor(cents[g]).float()).numpy()
        print(f" policy(centroid of true goal) argmax == correct: {(lo2.argmax(1) == correct).mean():.3f}")

for ck in sys.argv[1:]:
    main(ck)
