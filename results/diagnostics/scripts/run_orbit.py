"""Full ORBIT pretrain with config overrides on the seed-0 nav dataset; evaluate sampled + greedy."""
import sys, pickle, time, json, numpy as np, torch
from _paths import DIAG, nav_seed0  # noqa: E402  (repository on sys.path, cache folder)
torch.set_num_threads(1)
from interface.orbit import pretrain
from interface.orbit.config import make_config
from interface.orbit.experiments import evaluate_interface, make_user
tag = sys.argv[1]; variant = sys.argv[2]
kw = {}
import os
from interface.orbit.agent import OrbitAgent
enc = OrbitAgent.load(os.environ["ENC"]) if os.environ.get("ENC") else None
base = make_config("nav")
for a in sys.argv[3:]:
    k, v = a.split("="); kw[k] = type(getattr(base, k))(v) if getattr(base, k) is not None else int(v)
data = nav_seed0()
cfg = make_config("nav", variant, "quick", **kw)
t0 = time.time()
agent = pretrain(data, cfg, 0, log_path=f"{DIAG}/{tag}.jsonl", progress=False, encoder_from=enc)
agent.save(f"{DIAG}/{tag}.pt")
user = make_user("nav")
r = evaluate_interface("nav", agent.as_interface(), user, 500, 0)
agent.cfg.greedy = True
r2 = evaluate_interface("nav", agent.as_interface(), user, 500, 0)
print(tag, json.dumps({"train_s": round(time.time() - t0), "sampled": r, "greedy": r2, "kw": kw}), flush=True)
