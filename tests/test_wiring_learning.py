"""The learning wiring on tiny problems whose answers are known, not only the loss units.

* `iql_losses`, `advantage_weights`, `policy_step_loss` with networks whose last layer is set to
  constants, so every Q, V, logit and e_eta factor is a number written here: the values, the
  twin-Q minimum over the *target* network, the expectile's direction, the bootstrap, the
  advantage's sign, the AWR weights and e_eta's window are computed by hand.
* `train_values` on a one-step bandit: V must reach the 0.8-expectile of Q, Q the rewards.
* `pretrain` (vanilla IQL and ORBIT, tiny steps) on a two-goal corridor where one action is
  always better: the trained policy must prefer it, where BC only copies the data.
* The encoder loss with the discriminator on carries the confusion term.
* FineTuner: the trust region is measured against the frozen encoder (strictly positive after
  the first update) and holds the encoder back; Q10 trains the decoder.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math

import numpy as np
import pytest
import torch

from interface.dataset import Episode, TrajectoryDataset
from interface.orbit import FineTuner, OrbitAgent, make_config, pretrain
from interface.orbit import losses as L
from interface.orbit.data import TrajectoryTensors

P = importlib.import_module("interface.orbit.pretrain")  # the package exports pretrain()
CD = 4


def awr_weight(adv: float, cfg) -> float:
    """The AWR weight, by hand: beta2 is a temperature, min(exp(A / beta2), clip)."""
    assert cfg.beta2_convention == "temperature"
    return min(math.exp(adv / cfg.beta2), cfg.awr_clip)


def set_constant(linear: torch.nn.Module, bias: list) -> None:
    """Zero a last layer's weights and set its bias: the network outputs `bias` for any input."""
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.copy_(torch.tensor(bias, dtype=torch.float32).reshape(linear.bias.shape))


# --------------------------------------------------------------- a hand-built dataset
def _episode(rewards: list[float], actions: list[int], offset: float) -> Episode:
    n = len(rewards)
    s = offset + np.arange(n + 1, dtype=np.float32)[:, None] * np.float32([1, -1])
    x = np.zeros((n, CD), np.float32)
    x[:, int(offset) % CD] = 1.0
    return Episode(
        domain="nav",
        goal=0,
        states=s[:-1],
        next_states=s[1:],
        commands=x,
        actions=np.array(actions),
        rewards=np.array(rewards, np.float32),
        success=bool(sum(rewards)),
        meta={},
    )


HAND = [
    _episode([0, 0, 1], [0, 1, 2], 0.0),  # succeeds on its 3rd step
    _episode([0, 0, 0, 0], [3, 0, 1, 1], 1.0),  # times out after 4 steps
]

Q1T, Q2T = [0.0, -1.0, -2.0, 0.5], [0.3, -1.5, -1.0, 0.2]  # target twin heads
Q1, Q2 = [0.1, 0.2, 0.3, 0.4], [-0.4, -0.3, 0.0, 0.6]  # online twin heads
V = -0.8


def hand_agent(variant: str, **kw) -> tuple[OrbitAgent, TrajectoryTensors]:
    cfg = make_config("nav", variant, "tiny", command_dim=CD, **kw)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    set_constant(agent.q_target.net[-1], [Q1T, Q2T])
    set_constant(agent.q.net[-1], [Q1, Q2])
    set_constant(agent.v.v[-1], [V])
    data = TrajectoryTensors.from_dataset(TrajectoryDataset.from_episodes(HAND), cfg)
    return agent, data


def test_iql_losses_by_hand():
    """L_V: expectile of min(target twin Q)[a] - V; L_Q: both online heads against r + g(1-d)V'."""
    tau, gamma = 0.7, 0.9
    agent, data = hand_agent("vanilla_iql", expectile=tau, gamma=gamma)
    b, t = data.flat_b, data.flat_t
    c = data.commands[b, t]
    lv, lq = P.iql_losses(agent, data, b, t, c, c, agent.cfg)
    actions = [0, 1, 2, 3, 0, 1, 1]
    rewards = [-1, -1, 0, -1, -1, -1, -1]  # "neg": -1 per step, 0 on the success step
    done = [0, 0, 1, 0, 0, 0, 0]  # the success step; the timeout bootstraps
    lv_hand = lq_hand = 0.0
    for a, r, d in zip(actions, rewards, done, strict=True):
        u = min(Q1T[a], Q2T[a]) - V
        lv_hand += (tau if u >= 0 else 1 - tau) * u * u / 7
        target = r + gamma * (1 - d) * V
        lq_hand += ((Q1[a] - target) ** 2 + (Q2[a] - target) ** 2) / 7
    assert lv.item() == pytest.approx(lv_hand, rel=1e-5)
    assert lq.item() == pytest.approx(lq_hand, rel=1e-5)
    # gradients reach V through L_V and Q through L_Q only (targets are held fixed)
    (lv + lq).backward()
    assert agent.v.v[-1].bias.grad.abs().sum() > 0 and agent.q.net[-1].bias.grad.abs().sum() > 0
    assert all(p.grad is None for p in agent.q_target.parameters())


def test_advantage_weights_by_hand():
    """A = min(target twin Q)[a] - V at every real step, weighted by the AWR convention."""
    agent, data = hand_agent("vanilla_iql", beta2=0.5, awr_clip=2.5)
    cond = P.ValueConditioning("per_step", data.commands, data.lengths)
    w = P.advantage_weights(agent, data, cond, agent.cfg)
    adv = [min(Q1T[a], Q2T[a]) - V for a in [0, 1, 2, 3, 0, 1, 1]]
    assert [a > 0 for a in adv] == [True, False, False, True, True, False, False]
    assert w.tolist() == pytest.approx([awr_weight(a, agent.cfg) for a in adv], rel=1e-5)
    assert w.max().item() <= agent.cfg.awr_clip
    # BC baselines weight every step 1
    assert P.advantage_weights(agent, data, None, agent.cfg).tolist() == [1.0] * 7


LOGITS = [0.5, -0.2, 1.0, 0.0]


def _awr_hand(actions: list[int], weights: list[float]) -> float:
    logz = math.log(sum(math.exp(v) for v in LOGITS))
    return -sum(w * (LOGITS[a] - logz) for a, w in zip(actions, weights, strict=True)) / len(
        actions
    )


def test_policy_step_loss_by_hand_vanilla_iql():
    agent, data = hand_agent("vanilla_iql")
    set_constant(agent.policy.net[-1], LOGITS)
    b, t = data.flat_b, data.flat_t
    w = torch.tensor([0.5, 2.0, 1.0, 0.1, 3.0, 1.0, 0.25])
    loss, logs = P.policy_step_loss(agent, data, b, t, w, agent.cfg)
    want = _awr_hand([0, 1, 2, 3, 0, 1, 1], w.tolist())
    assert loss.item() == pytest.approx(want, rel=1e-5) and logs["awr"] == pytest.approx(want)


def test_policy_step_loss_by_hand_orbit_window_and_vib():
    """e_eta over the last W = 3 steps: n = min(t + 1, W) equal factors N(m, s^2) combine to
    N(m, s^2 / n), and the loss adds beta3 * KL(N(m, s^2/n) || N(0, 1))."""
    agent, data = hand_agent("orbit", history_window=3, beta3=0.5)
    set_constant(agent.policy.net[-1], LOGITS)
    mu, pre = [0.3, -0.2], [0.0, 1.0]
    set_constant(agent.hist_encoder.factor[-1], mu + pre)
    std = [math.log1p(math.exp(p)) + 1e-3 for p in pre]  # softplus + MIN_STD
    b, t = data.flat_b, data.flat_t
    w = torch.tensor([0.5, 2.0, 1.0, 0.1, 3.0, 1.0, 0.25])
    loss, logs = P.policy_step_loss(agent, data, b, t, w, agent.cfg)
    kl = []
    for step in t.tolist():
        n = min(step + 1, 3)
        kl.append(
            sum(
                0.5 * (s * s / n + m * m - 1 - math.log(s * s / n))
                for m, s in zip(mu, std, strict=True)
            )
        )
    vib = sum(kl) / len(kl)
    awr = _awr_hand([0, 1, 2, 3, 0, 1, 1], w.tolist())
    assert logs["vib_eta"] == pytest.approx(vib, rel=1e-5)
    assert logs["awr"] == pytest.approx(awr, rel=1e-5)
    assert loss.item() == pytest.approx(awr + 0.5 * vib, rel=1e-5)


# --------------------------------------------------------------- a one-step bandit
def bandit() -> TrajectoryDataset:
    """4 goals (the command is their one-hot) x 4 actions x 8 one-step episodes; the action equal
    to the goal succeeds. Every step is terminal, so Q = r: 0 for the goal's action, -1 else."""
    dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], np.float32)
    eps = []
    for g in range(4):
        for a in range(4):
            for _ in range(8):
                x = np.zeros((1, CD), np.float32)
                x[0, g] = 1.0
                s = np.zeros((1, 2), np.float32)
                eps.append(
                    Episode(
                        domain="nav",
                        goal=g,
                        states=s,
                        next_states=s + 0.5 * dirs[a],
                        commands=x,
                        actions=np.array([a]),
                        rewards=np.array([float(a == g)], np.float32),
                        success=a == g,
                        meta={},
                    )
                )
    return TrajectoryDataset.from_episodes(eps)


def test_train_values_learns_the_bandit_expectile():
    """With a quarter of the data succeeding, the tau-expectile v of {0 (p = 1/4), -1 (3/4)}
    solves tau * 1/4 * (0 - v) = (1 - tau) * 3/4 * (v + 1): v = -0.15 / 0.35 at tau = 0.8.
    So A = +0.43 for the goal's action and -0.57 for the others."""
    tau = 0.8
    cfg = make_config(
        "nav",
        "vanilla_iql",
        "tiny",
        command_dim=CD,
        expectile=tau,
        timeout_bootstraps=False,
        lr=1e-2,
        target_tau=0.2,
        batch_size=64,
        value_hidden=16,
    )
    v_hand = -(1 - tau) * 0.75 / (tau * 0.25 + (1 - tau) * 0.75)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    data = TrajectoryTensors.from_dataset(bandit(), cfg)
    agent = OrbitAgent(cfg)
    cond = P.value_conditioning(agent, data, cfg)
    P.train_values(agent, data, cond, cfg, gen, P.JsonlLogger(None), 200, progress=False)
    agent.eval()
    with torch.no_grad():
        x, s = torch.eye(4), torch.zeros(4, 2)
        q = torch.minimum(*agent.q_target(s, x))
        v = agent.v(s, x)
    assert torch.allclose(q, torch.eye(4) - 1.0, atol=0.05), q
    assert torch.allclose(v, torch.full((4,), v_hand), atol=0.04), (v, v_hand)
    w = P.advantage_weights(agent, data, cond, cfg).view(4, 4, 8)  # (goal, action, repeat)
    want = torch.tensor(
        [[awr_weight((a == g) - 1.0 - v_hand, cfg) for a in range(4)] for g in range(4)]
    )
    assert torch.allclose(w.mean(-1), want, rtol=0.1), (w.mean(-1), want)
    assert (w[torch.arange(4), torch.arange(4)] > 1).all() and (w.sum() > 0)


# --------------------------------------------------------------- a two-goal corridor
TYPES = ("T", "ATT", "AATT")
"""Action sequences: T = toward the goal, A = away (the far wall stops a second A). Every
episode succeeds, later after each A: T is the better action in every state."""


def corridor_episode(goal: int, seq: str) -> Episode:
    d = 1.0 if goal == 0 else -1.0  # goal 0 at x = +0.5 (action 0, right), goal 1 at x = -0.5
    toward, away = (0, 2) if goal == 0 else (2, 0)
    p, s, ns, acts, r = 0, [], [], [], []
    for c in seq:
        s.append([0.5 * d * p, 0.0])
        acts.append(toward if c == "T" else away)
        p = p + 1 if c == "T" else max(p - 1, -1)
        ns.append([0.5 * d * p, 0.0])
        r.append(float(p == 1))
    x = np.zeros((len(seq), CD), np.float32)
    x[:, goal] = 1.0
    return Episode(
        domain="nav",
        goal=goal,
        states=np.array(s, np.float32),
        next_states=np.array(ns, np.float32),
        commands=x,
        actions=np.array(acts),
        rewards=np.array(r, np.float32),
        success=True,
        meta={},
    )


def corridor() -> TrajectoryDataset:
    return TrajectoryDataset.from_episodes(
        [corridor_episode(g, seq) for g in (0, 1) for seq in TYPES for _ in range(8)]
    )


def small(variant: str, **kw):
    return make_config(
        "nav",
        variant,
        "tiny",
        command_dim=CD,
        lr=1e-2,
        target_tau=0.2,
        batch_size=64,
        value_hidden=16,
        policy_hidden=16,
        hist_hidden=16,
        hist_hidden2=16,
        traj_embed_hidden=16,
        traj_gru_hidden=16,
        decoder_hidden=16,
        policy_dropout=0.0,
        **kw,
    )


def toward_probability(agent: OrbitAgent) -> dict[tuple[int, int], float]:
    """pi(toward | s, x) at the start (p = 0) and at the far wall (p = -1), for each goal."""
    out = {}
    with torch.no_grad():
        for g in (0, 1):
            toward = 0 if g == 0 else 2
            for p in (0, -1):
                s = torch.tensor([[0.5 * (1.0 if g == 0 else -1.0) * p, 0.0]])
                x = torch.zeros(1, CD)
                x[0, g] = 1.0
                if agent.cfg.variant == "vanilla_iql":
                    cond = x
                else:
                    cond, _ = agent.hist_encoder(
                        s[:, None], x[:, None], torch.ones(1, 1, dtype=bool)
                    )
                out[g, p] = torch.softmax(agent.policy(s, cond), -1)[0, toward].item()
    return out


@pytest.mark.parametrize("variant", ["orbit", "vanilla_iql"])
def test_pretrained_policy_prefers_the_better_action(variant):
    """The data take T 3 times in 5 at the start and 2 in 3 at the wall (BC copies that);
    advantage weighting must make T clearly the policy's choice in every state."""
    cfg = small(variant, encoder_steps=40, value_steps=200, policy_steps=150)
    agent = pretrain(corridor(), cfg, seed=0, progress=False)
    p = toward_probability(agent)
    assert min(p.values()) > 0.85, p


def test_behaviour_cloning_does_not_prefer_it():
    """The same code with every weight 1 (BC) stays near the data's frequencies: the preference
    above comes from the advantages, not from the data alone."""
    agent = pretrain(
        corridor(), small("bc", encoder_steps=40, policy_steps=150), seed=0, progress=False
    )
    p = toward_probability(agent)
    assert max(p.values()) < 0.75, p


# --------------------------------------------------------------- discriminator (pushing)
def test_encoder_loss_with_discriminator_includes_the_confusion_term(tmp_path):
    """Logged loss = RPE ("halves": pos/2 + neg/6 + nda/6 + nda_pos/6) + beta1 VIB
    + discriminator_weight * confusion, and the discriminator trains."""
    cfg = make_config(
        "pushing",
        "orbit",
        "tiny",
        command_dim=CD,
        traj_gru_hidden=16,
        traj_embed_hidden=16,
        encoder_steps=3,
        encoder_batch=8,
        discriminator_weight=0.7,
        log_every=1,
    )
    assert cfg.use_discriminator and cfg.rpe_weighting == "halves"
    rng = np.random.default_rng(0)
    eps = []
    for i in range(12):
        n = 3 + i % 3
        s = rng.normal(size=(n + 1, 4)).astype(np.float32)
        r = np.zeros(n, np.float32)
        r[-1] = float(i % 2 == 0)
        eps.append(
            Episode(
                "pushing",
                0,
                s[:-1],
                s[1:],
                rng.normal(size=(n, CD)).astype(np.float32),
                rng.integers(0, 8, n),
                r,
                bool(i % 2 == 0),
                {},
            )
        )
    data = TrajectoryTensors.from_dataset(TrajectoryDataset.from_episodes(eps), cfg)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    d0 = [p.clone() for p in agent.discriminator.parameters()]
    log = P.JsonlLogger(tmp_path / "log.jsonl")
    P.train_trajectory_encoder(agent, data, cfg, torch.Generator().manual_seed(0), log, False)
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(lines) == 3
    for rec in lines:
        rpe = rec["rpe_pos"] / 2 + (rec["rpe_neg"] + rec["rpe_nda"] + rec["rpe_nda_pos"]) / 6
        want = rpe + cfg.beta1 * rec["vib"] + 0.7 * rec["confusion"]
        assert rec["confusion"] > 0.1 and rec["disc"] > 0
        assert rec["loss"] == pytest.approx(want, rel=1e-5), rec
    assert any(
        not torch.equal(a, b) for a, b in zip(d0, agent.discriminator.parameters(), strict=True)
    )


# --------------------------------------------------------------- fine-tuning
def encoder_drift(ft: FineTuner, data: TrajectoryTensors) -> float:
    """KL(frozen e_phi || tuned e_phi) over every offline step (eval mode)."""
    with torch.no_grad():
        mu_bar, std_bar, _ = ft.frozen_encoder(data.states, data.commands, data.labels)
        ft.agent.traj_encoder.eval()
        mu, std, _ = ft.agent.traj_encoder(data.states, data.commands, data.labels)
        valid = torch.arange(data.t_max)[None] < data.lengths[:, None]
        return L.trust_region_loss(mu_bar, std_bar, mu, std, valid).item()


def test_trust_region_is_taken_against_the_frozen_encoder_and_holds_it_back():
    offline = corridor()
    cfg = small("orbit", finetune_lr=1e-2, beta4=5.0)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    online = [corridor_episode(1, "AATT"), corridor_episode(0, "ATT"), corridor_episode(1, "T")]
    ft = FineTuner(agent, offline, seed=0)
    logs = ft.update(online[0], n_steps=1, m_steps=0)
    assert logs["trust_region"] == pytest.approx(0.0, abs=1e-7)  # nothing has moved yet
    logs = ft.update(online[1], n_steps=2, m_steps=0)
    assert logs["trust_region"] > 1e-5, logs  # the encoder moved away from the frozen one
    free = FineTuner(agent, offline, config=dataclasses.replace(cfg, beta4=0.0), seed=0)
    for ep, n in zip(online[:2], (1, 2), strict=True):
        assert "trust_region" not in free.update(ep, n_steps=n, m_steps=0)
    data = TrajectoryTensors.from_dataset(offline, cfg)
    held, moved = encoder_drift(ft, data), encoder_drift(free, data)
    assert moved > 0 and held < 0.5 * moved, (held, moved)


def test_online_from_scratch_trains_the_decoder_and_finetuning_freezes_it():
    ep = corridor_episode(0, "ATT")
    cfg = small("no_pretraining", finetune_lr=1e-2)
    torch.manual_seed(0)
    ft = FineTuner(OrbitAgent(cfg), None, seed=0)
    d0 = {k: v.clone() for k, v in ft.agent.decoder.state_dict().items()}
    ft.update(ep, n_steps=2, m_steps=1)
    assert any(not torch.equal(d0[k], v) for k, v in ft.agent.decoder.state_dict().items())
    tuned = FineTuner(OrbitAgent(small("orbit")), corridor(), seed=0)
    d0 = {k: v.clone() for k, v in tuned.agent.decoder.state_dict().items()}
    tuned.update(ep, n_steps=2, m_steps=1)
    assert all(torch.equal(d0[k], v) for k, v in tuned.agent.decoder.state_dict().items())
