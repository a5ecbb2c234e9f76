"""The compiled IQL value step (interface/orbit/iql_kernel.py) against torch autograd.

* dropout off: `train_values(fused=True)` and the torch path give the same losses and weights
  over 20 steps, for both conditioning layouts and with the lander's sigmoid outputs;
* dropout on: the kernel's masks are re-drawn from the same seed (their positions depend only
  on the array sizes), applied in a torch reference written from the losses' definitions, and
  one step must give the same losses, weights and target weights;
* the dropout law: the share of zeroed elements is p, the rest are scaled by 1 / (1 - p).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from interface.orbit import OrbitAgent, make_config
from interface.orbit import iql_kernel as K
from interface.orbit.data import TrajectoryTensors
from interface.orbit.experiments import collect_offline, make_user

P = importlib.import_module("interface.orbit.pretrain")


class ListLog:
    def __init__(self) -> None:
        self.rows: list[dict] = []

    def log(self, stage: str, step: int, **values: float) -> None:
        self.rows.append(values)


@pytest.fixture(scope="module")
def nav_data():
    return collect_offline("nav", [make_user("nav", "scripted", 0)], 2, 20, seed=0)


def make(nav_data, kind: str, **over):
    cfg = make_config("nav", "orbit", "tiny", log_every=1, **over)
    tt = TrajectoryTensors.from_dataset(nav_data, cfg)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    shape = (tt.n, cfg.latent_dim) if kind == "full" else (tt.n, tt.t_max, cfg.latent_dim)
    cond = P.ValueConditioning(kind, torch.randn(shape), tt.lengths)
    return cfg, tt, agent, cond


@pytest.mark.parametrize(
    "kind, sigmoid", [("full", False), ("per_step", False), ("full", True), ("per_step", True)]
)
def test_fused_values_stage_equals_torch_without_dropout(nav_data, kind, sigmoid):
    cfg, tt, a, cond = make(nav_data, kind, value_dropout=0.0, value_sigmoid=sigmoid)
    b = copy.deepcopy(a)
    la, lb = ListLog(), ListLog()
    P.train_values(a, tt, cond, cfg, torch.Generator().manual_seed(3), la, 20, False, fused=True)
    P.train_values(b, tt, cond, cfg, torch.Generator().manual_seed(3), lb, 20, False, fused=False)
    for ra, rb in zip(la.rows, lb.rows, strict=True):
        assert ra["loss_v"] == pytest.approx(rb["loss_v"], rel=1e-4, abs=1e-6)
        assert ra["loss_q"] == pytest.approx(rb["loss_q"], rel=1e-4, abs=1e-6)
    moved = 0.0
    for (name, pa), pb, p0 in zip(
        a.named_parameters(), b.parameters(), OrbitAgent(cfg).parameters(), strict=True
    ):
        assert torch.allclose(pa, pb, atol=2e-6), name
        moved = max(moved, (pa - p0).abs().max().item())
    for pa, pb in zip(a.q_target.parameters(), b.q_target.parameters(), strict=True):
        assert torch.allclose(pa, pb, atol=2e-6)
    assert moved > 1e-3  # the weights did train


def reference_step(agent, tt, cond, cfg, bi, ti, masks):
    """One IQL step from the definitions, in torch, with given dropout multipliers."""
    qm1, qm2, vm1, vm2, km1, km2 = (torch.from_numpy(m) for m in masks)
    ql = [m for m in agent.q.net if hasattr(m, "weight")]
    tl = [m for m in agent.q_target.net if hasattr(m, "weight")]
    vl = [m for m in agent.v.v if hasattr(m, "weight")]

    def q_net(layers, x, m1, m2):
        h = torch.relu(torch.baddbmm(layers[0].bias, x.expand(2, *x.shape), layers[0].weight))
        h = torch.relu(torch.baddbmm(layers[1].bias, h * m1, layers[1].weight))
        return torch.baddbmm(layers[2].bias, h * m2, layers[2].weight)

    c, cn = cond(bi, ti)
    xs = torch.cat([tt.states[bi, ti], c], -1)
    xn = torch.cat([tt.next_states[bi, ti], cn], -1)
    a = tt.actions[bi, ti]
    with torch.no_grad():
        qt = q_net(tl, xs, km1, km2)
        q_tgt = torch.minimum(qt[0], qt[1]).gather(1, a[:, None]).squeeze(1)
    x = torch.cat([xs, xn])
    h = torch.relu(F.linear(x, vl[0].weight, vl[0].bias)) * vm1
    h = torch.relu(F.linear(h, vl[1].weight, vl[1].bias)) * vm2
    v = F.linear(h, vl[2].weight, vl[2].bias).squeeze(-1)
    v_s, v_next = v[: len(bi)], v[len(bi) :].detach()
    u = q_tgt - v_s
    lv = (torch.where(u < 0, 1 - cfg.expectile, cfg.expectile) * u**2).mean()
    q = q_net(ql, xs, qm1, qm2)
    y = tt.value_rewards[bi, ti] + cfg.gamma * (1 - tt.terminals[bi, ti]) * v_next
    lq = sum(((q[e].gather(1, a[:, None]).squeeze(1) - y) ** 2).mean() for e in range(2))
    # eps = 0.01 (also in the kernel's Adam): a first Adam step is ~lr sign(g), which turns
    # float32 rounding of a near-zero gradient into a full step; with eps this large the step
    # is smooth in g, so comparing weights compares gradients
    opt = torch.optim.Adam([*agent.v.parameters(), *agent.q.parameters()], lr=cfg.lr, eps=0.01)
    (lv + lq).backward()
    opt.step()
    P.soft_update(agent.q_target, agent.q, cfg.target_tau)
    return lv.item(), lq.item()


@pytest.mark.parametrize("kind", ["full", "per_step"])
def test_fused_step_with_dropout_equals_torch_with_the_same_masks(nav_data, kind):
    cfg, tt, a, cond = make(nav_data, kind, value_dropout=0.2)
    ref = copy.deepcopy(a)
    bi, ti = tt.sample_steps(cfg.batch_size, torch.Generator().manual_seed(5))
    B, H, p = cfg.batch_size, cfg.value_hidden, cfg.value_dropout
    # iql_step draws Q' (two layers), V (two, over s_t and s_{t+1}), then Q (two), in that order
    K.seed(11)
    shapes = [(2, B, H), (2, B, H), (2 * B, H), (2 * B, H), (2, B, H), (2, B, H)]
    masks = []
    for shape in shapes:
        m = np.ones(shape, np.float32)
        K._dropout_(m, p, np.float32(1 / (1 - p)))
        masks.append(m)
    km1, km2, vm1, vm2, qm1, qm2 = masks
    lv_ref, lq_ref = reference_step(ref, tt, cond, cfg, bi, ti, (qm1, qm2, vm1, vm2, km1, km2))
    step = K.FusedValueStep(
        a.q, a.q_target, a.v, tt, cond.table, kind != "full", cfg, dropout_seed=11, adam_eps=0.01
    )
    a.train()
    lv, lq = step(bi, ti)
    assert lv == pytest.approx(lv_ref, rel=1e-5) and lq == pytest.approx(lq_ref, rel=1e-5)
    for (name, pa), pb in zip(a.named_parameters(), ref.parameters(), strict=True):
        assert torch.allclose(pa, pb, atol=1e-6), name
    for pa, pb in zip(a.q_target.parameters(), ref.q_target.parameters(), strict=True):
        assert torch.allclose(pa, pb, atol=1e-7)
    assert all((m == 0).any() for m in masks)  # every layer dropped something


def test_kernel_dropout_law():
    p, n = 0.01, 2_000_000
    K.seed(0)
    x = np.ones(n, np.float32)
    K._dropout_(x, p, np.float32(1 / (1 - p)))
    dropped = int((x == 0).sum())
    assert abs(dropped - p * n) < 5 * (n * p * (1 - p)) ** 0.5
    assert np.allclose(x[x != 0], 1 / (1 - p))
    # gaps between dropped positions are geometric: no clumping at the start of the array
    first, second = (x[: n // 2] == 0).sum(), (x[n // 2 :] == 0).sum()
    assert abs(int(first) - int(second)) < 5 * (n / 2 * p) ** 0.5 * 2


def test_fused_is_the_cpu_default_and_trains_deterministically(nav_data):
    cfg, tt, a0, cond = make(nav_data, "full")
    runs = {}
    for name, fused in [("default", None), ("again", None), ("fused", True), ("torch", False)]:
        agent = copy.deepcopy(a0)
        torch.manual_seed(7)  # the dropout seed comes from torch's global generator
        gen = torch.Generator().manual_seed(3)
        P.train_values(agent, tt, cond, cfg, gen, ListLog(), 10, False, fused=fused)
        runs[name] = list(agent.parameters())

    def same(x: str, y: str) -> bool:
        return all(torch.equal(p, q) for p, q in zip(runs[x], runs[y], strict=True))

    assert same("default", "again") and same("default", "fused") and not same("default", "torch")


def policy_stage(nav_data, agent, cfg, fused: bool):
    tt = TrajectoryTensors.from_dataset(nav_data, cfg)
    weights = torch.rand(tt.n_steps, generator=torch.Generator().manual_seed(2)) * 3
    torch.manual_seed(7)
    log = ListLog()
    P.train_policy(
        agent, tt, weights, cfg, torch.Generator().manual_seed(3), log, False, fused=fused
    )
    return log.rows


def test_fused_policy_stage_equals_torch_without_dropout(nav_data):
    """e_eta trains jointly for 5 steps, then pi alone on the cache for 20: fused, both phases
    equal torch's, and the cached steps carry on the joint phase's Adam moments (kept in the
    torch optimiser's state) and the cosine schedules."""
    cfg = make_config("nav", "orbit", "tiny", log_every=1, policy_dropout=0.0, policy_steps=25)
    cfg = dataclasses.replace(cfg, history_encoder_steps=5)
    torch.manual_seed(0)
    a = OrbitAgent(cfg)
    b, start = copy.deepcopy(a), copy.deepcopy(a)
    ra, rb = policy_stage(nav_data, a, cfg, True), policy_stage(nav_data, b, cfg, False)
    for x, y in zip(ra, rb, strict=True):
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-4)
    for (name, pa), pb, p0 in zip(
        a.policy.named_parameters(), b.policy.parameters(), start.policy.parameters(), strict=True
    ):
        assert torch.allclose(pa, pb, atol=2e-6), name
        assert (pa - p0).abs().max() > 2e-4  # pi did train
    for (name, pa), pb, p0 in zip(
        a.hist_encoder.named_parameters(),
        b.hist_encoder.parameters(),
        start.hist_encoder.parameters(),
        strict=True,
    ):
        assert torch.allclose(pa, pb, atol=2e-6), name
        assert (pa - p0).abs().max() > 2e-4  # e_eta did train


def test_fused_policy_step_with_dropout_equals_torch_with_the_same_masks(nav_data):
    cfg = make_config("nav", "orbit", "tiny", policy_dropout=0.3)
    tt = TrajectoryTensors.from_dataset(nav_data, cfg)
    torch.manual_seed(0)
    a = OrbitAgent(cfg)
    ref = copy.deepcopy(a)
    cache = torch.randn(tt.n_steps, cfg.latent_dim)
    weights = torch.rand(tt.n_steps, generator=torch.Generator().manual_seed(2)) * 3
    i = torch.randint(0, tt.n_steps, (cfg.batch_size,), generator=torch.Generator().manual_seed(4))
    B, H, p = cfg.batch_size, cfg.policy_hidden, cfg.policy_dropout
    K.seed(11)
    masks = []
    for _ in range(2):
        m = np.ones((B, H), np.float32)
        K._dropout_(m, p, np.float32(1 / (1 - p)))
        masks.append(torch.from_numpy(m))
    lin = [m for m in ref.policy.net if hasattr(m, "weight")]
    x = torch.cat([tt.states[tt.flat_b[i], tt.flat_t[i]], cache[i]], -1)
    h = torch.relu(F.linear(x, lin[0].weight, lin[0].bias)) * masks[0]
    h = torch.relu(F.linear(h, lin[1].weight, lin[1].bias)) * masks[1]
    logits = F.linear(h, lin[2].weight, lin[2].bias)
    a_t = tt.actions[tt.flat_b[i], tt.flat_t[i]]
    loss_ref = -(torch.log_softmax(logits, -1).gather(1, a_t[:, None]).squeeze(1) * weights[i])
    loss_ref = loss_ref.mean()
    opt = torch.optim.Adam(ref.policy.parameters(), lr=cfg.lr, eps=0.01)  # why: see above
    loss_ref.backward()
    opt.step()
    step = K.FusedPolicyStep(a.policy, tt, cache, weights, cfg, dropout_seed=11, adam_eps=0.01)
    loss = step(i, cfg.lr)
    assert loss == pytest.approx(loss_ref.item(), rel=1e-5)
    for (name, pa), pb in zip(a.policy.named_parameters(), ref.policy.parameters(), strict=True):
        assert torch.allclose(pa, pb, atol=1e-6), name


def test_fused_joint_step_with_dropout_equals_torch_with_the_same_masks(nav_data):
    """One joint pi + e_eta step: pi's dropout masks re-drawn from the kernel's seed, e_eta on
    the torch path's padded windows (the kernel skips the padded rows), AWR + beta3 VIB, and
    Adam with a learning rate per group. Its Adam state lands in the torch optimiser."""
    cfg = make_config("nav", "orbit", "tiny", policy_dropout=0.3, beta3=0.5)
    tt = TrajectoryTensors.from_dataset(nav_data, cfg)
    torch.manual_seed(0)
    a = OrbitAgent(cfg)
    ref = copy.deepcopy(a)
    weights = torch.rand(tt.n_steps, generator=torch.Generator().manual_seed(2)) * 3
    i = torch.randint(0, tt.n_steps, (cfg.batch_size,), generator=torch.Generator().manual_seed(4))
    assert (tt.flat_t[i] < cfg.history_window - 1).any()  # some windows are padded
    B, H, p = cfg.batch_size, cfg.policy_hidden, cfg.policy_dropout
    K.seed(11)
    masks = []
    for _ in range(2):
        m = np.ones((B, H), np.float32)
        K._dropout_(m, p, np.float32(1 / (1 - p)))
        masks.append(torch.from_numpy(m))
    b, t = tt.flat_b[i], tt.flat_t[i]
    ws, wx, mask = tt.windows(b, t, cfg.history_window)
    cond, std = ref.hist_encoder(ws, wx, mask)
    vib = (0.5 * (std.pow(2) + cond.pow(2) - 1 - std.pow(2).log()).sum(-1)).mean()
    lin = [m for m in ref.policy.net if hasattr(m, "weight")]
    x = torch.cat([tt.states[b, t], cond], -1)
    h = torch.relu(F.linear(x, lin[0].weight, lin[0].bias)) * masks[0]
    h = torch.relu(F.linear(h, lin[1].weight, lin[1].bias)) * masks[1]
    logits = F.linear(h, lin[2].weight, lin[2].bias)
    a_t = tt.actions[b, t]
    awr = -(torch.log_softmax(logits, -1).gather(1, a_t[:, None]).squeeze(1) * weights[i]).mean()
    lr_pi, lr_hist = 1e-3, 4e-4
    groups = [
        {"params": list(ref.policy.parameters()), "lr": lr_pi},
        {"params": list(ref.hist_encoder.parameters()), "lr": lr_hist},
    ]
    opt = torch.optim.Adam(groups, eps=0.01)  # eps: see the value step's dropout test
    (awr + cfg.beta3 * vib).backward()
    opt.step()
    mine = torch.optim.Adam(
        [{"params": list(a.policy.parameters())}, {"params": list(a.hist_encoder.parameters())}],
        fused=True,
    )
    step = K.FusedJointStep(
        a.policy, a.hist_encoder, tt, weights, cfg, mine, dropout_seed=11, adam_eps=0.01
    )
    loss, awr_k, vib_k = step(i, lr_pi, lr_hist)
    assert awr_k == pytest.approx(awr.item(), rel=1e-5)
    assert vib_k == pytest.approx(vib.item(), rel=1e-5)
    assert loss == pytest.approx((awr + cfg.beta3 * vib).item(), rel=1e-5)
    for net in ("policy", "hist_encoder"):
        mods = getattr(a, net), getattr(ref, net)
        for (name, pa), pb in zip(mods[0].named_parameters(), mods[1].parameters(), strict=True):
            assert torch.allclose(pa, pb, atol=1e-6), (net, name)
            st, st_ref = mine.state[pa], opt.state[pb]
            assert int(st["step"]) == 1
            assert torch.allclose(st["exp_avg_sq"], st_ref["exp_avg_sq"], rtol=1e-4, atol=1e-12)
