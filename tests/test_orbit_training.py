"""ORBIT training end to end on tiny configs: checkpoints, fine-tuning invariants, learning."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from interface.orbit import CheckpointError, FineTuner, OrbitAgent, make_config, pretrain
from interface.orbit.experiments import collect_offline, evaluate_interface, make_user
from interface.orbit.finetune import half_and_half


@pytest.fixture(scope="module")
def nav_data():
    user = make_user("nav", "scripted", 0)
    return collect_offline("nav", [user], n_interfaces=2, episodes_per=40, seed=0)


@pytest.fixture(scope="module")
def tiny_agent(nav_data):
    cfg = make_config("nav", "orbit", "tiny")
    return pretrain(nav_data, cfg, seed=0, progress=False)


def test_checkpoint_round_trip(tiny_agent, tmp_path):
    path = tiny_agent.save(tmp_path / "a.pt")
    back = OrbitAgent.load(path)
    assert back.cfg == tiny_agent.cfg
    sd1, sd2 = tiny_agent.state_dict(), back.state_dict()
    assert sd1.keys() == sd2.keys()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    ck = torch.load(path, weights_only=True)
    assert ck["domain"] == "nav" and ck["variant"] == "orbit" and "torch" in ck["versions"]
    # same actions on the same inputs
    rng = np.random.default_rng(0)
    s, x = rng.normal(size=(5, 2)).astype(np.float32), rng.random((5, 128)).astype(np.float32)
    i1, i2 = tiny_agent.as_interface(), back.as_interface()
    i1.reset(5)
    i2.reset(5)
    for _ in range(3):
        assert np.array_equal(i1.act(s, x), i2.act(s, x))


def test_bad_checkpoints_give_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        OrbitAgent.load(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match="not a readable"):
        OrbitAgent.load(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not an ORBIT checkpoint"):
        OrbitAgent.load(other)


def test_truncated_checkpoint(tiny_agent, tmp_path):
    path = tiny_agent.save(tmp_path / "a.pt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        OrbitAgent.load(path)


def test_half_and_half_mix():
    g = torch.Generator().manual_seed(0)
    off, on = half_and_half(16, 100, 3, g)
    assert len(off) == 8 and len(on) == 8
    assert off.max() < 100 and on.max() < 3
    off, on = half_and_half(16, 0, 3, g)  # Q10: no offline data
    assert len(off) == 0 and len(on) == 16


def test_finetune_batches_are_half_offline(tiny_agent, nav_data):
    ft = FineTuner(tiny_agent, nav_data, seed=0)
    ft.update(nav_data.episode(0), n_steps=1, m_steps=0)
    batch, off = ft._batch(16)
    k = len(off)
    assert k == 8 and batch.n == 16 and off.max() < nav_data.n_episodes
    b, _ = ft._transitions(batch, k, 256)
    assert int((b < k).sum()) == 128  # transitions: exactly half from the offline trajectories


def with_trust_region(agent: OrbitAgent):
    """The paper's beta4 = 1 (also the nav "paper" preset's; the "tuned" preset uses 0)."""
    import dataclasses

    return dataclasses.replace(agent.cfg, beta4=1.0)


def test_finetune_without_trust_region_skips_it(tiny_agent, nav_data):
    import dataclasses

    assert tiny_agent.cfg.beta4 == 1.0  # the paper's nav value
    ft = FineTuner(tiny_agent, nav_data, dataclasses.replace(tiny_agent.cfg, beta4=0.0), seed=0)
    assert ft.cfg.beta4 == 0.0
    logs = ft.update(nav_data.episode(1), n_steps=2, m_steps=1)
    assert "trust_region" not in logs


def test_value_stage_single_backward_equals_two_optimisers(nav_data):
    """train_values' one Adam over Q and V (torch path) gives IQL's two-optimiser update
    exactly."""
    import copy

    from interface.orbit.data import TrajectoryTensors

    P = __import__("importlib").import_module("interface.orbit.pretrain")
    cfg = make_config("nav", "orbit", "tiny")
    tt = TrajectoryTensors.from_dataset(nav_data, cfg)
    torch.manual_seed(0)
    a = OrbitAgent(cfg)
    b = copy.deepcopy(a)
    cond = P.ValueConditioning("full", torch.randn(tt.n, cfg.latent_dim), tt.lengths)
    torch.manual_seed(1)  # the same dropout masks for both
    P.train_values(
        a,
        tt,
        cond,
        cfg,
        torch.Generator().manual_seed(3),
        P.JsonlLogger(None),
        5,
        progress=False,
        fused=False,  # the torch path (tests/test_iql_kernel.py checks the fused one against it)
    )
    torch.manual_seed(1)
    gen = torch.Generator().manual_seed(3)
    v_opt = torch.optim.Adam(b.v.parameters(), lr=cfg.lr, fused=True)
    q_opt = torch.optim.Adam(b.q.parameters(), lr=cfg.lr, fused=True)
    b.train()
    for _ in range(5):
        bb, t = tt.sample_steps(cfg.batch_size, gen)
        c, cn = cond(bb, t)
        lv, lq = P.iql_losses(b, tt, bb, t, c, cn, cfg)
        v_opt.zero_grad()
        lv.backward()
        v_opt.step()
        q_opt.zero_grad()
        lq.backward()
        q_opt.step()
        P.soft_update(b.q_target, b.q, cfg.target_tau)
    for (name, pa), pb in zip(a.named_parameters(), b.parameters(), strict=True):
        assert torch.allclose(pa, pb, atol=1e-6), name


def test_finetune_freezes_decoder_and_updates_policy(tiny_agent, nav_data):
    ft = FineTuner(tiny_agent, nav_data, with_trust_region(tiny_agent), seed=0)
    dec0 = {k: v.clone() for k, v in ft.agent.decoder.state_dict().items()}
    bar0 = {k: v.clone() for k, v in ft.frozen_encoder.state_dict().items()}
    enc0 = {k: v.clone() for k, v in ft.agent.traj_encoder.state_dict().items()}
    pol0 = ft.policy_state_dict()
    logs = ft.update(nav_data.episode(1), n_steps=3, m_steps=3)
    assert "trust_region" in logs and "rpe_nda" not in logs  # no NDA while fine-tuning
    assert all(torch.equal(dec0[k], v) for k, v in ft.agent.decoder.state_dict().items())
    assert all(torch.equal(bar0[k], v) for k, v in ft.frozen_encoder.state_dict().items())
    assert any(not torch.equal(enc0[k], v) for k, v in ft.agent.traj_encoder.state_dict().items())
    pol1 = ft.policy_state_dict()
    assert pol0.keys() == pol1.keys()
    assert any(not torch.equal(pol0[k], pol1[k]) for k in pol0)
    # the caller's agent is untouched (the tuner trains its own copy)
    assert all(torch.equal(v, tiny_agent.state_dict()[k]) for k, v in pol0.items())


def test_finetune_from_worker_thread_and_swap(tiny_agent, nav_data):
    ft = FineTuner(tiny_agent, nav_data, seed=1)
    live = OrbitAgent.from_checkpoint(tiny_agent.checkpoint()).as_interface()
    v0 = live.version
    errors = []
    acting = threading.Event()

    def work():
        try:
            acting.wait(10)  # train only once the interface is acting
            ft.update(nav_data.episode(2), n_steps=2, m_steps=2)
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    th = threading.Thread(target=work)
    th.start()
    live.reset(1)
    acts = 0
    while th.is_alive():  # the interface keeps acting while the worker trains
        live.act(np.zeros((1, 2), np.float32), np.zeros((1, 128), np.float32))
        acts += 1
        acting.set()
    th.join()
    assert not errors
    assert acts >= 2, f"the interface acted {acts} times while the worker trained"
    live.load_policy_state_dict(ft.policy_state_dict())
    assert live.version != v0


def test_online_from_scratch_trains_decoder(nav_data):
    from interface.orbit.experiments import online_from_scratch

    cfg = make_config("nav", "no_pretraining", "tiny", online_steps_cap=2, batch_size=32)
    agent, curve = online_from_scratch(
        cfg, "nav", make_user("nav"), episodes=3, seed=0, progress=False
    )
    assert len(curve) == 3 and all(0 < c["length"] <= 200 for c in curve)


@pytest.mark.parametrize(
    "variant",
    ["bc", "vanilla_iql", "no_history_encoder", "partial_traj_embedding", "end_to_end_encoder"],
)
def test_variants_train_and_act(variant, nav_data):
    cfg = make_config("nav", variant, "tiny", encoder_steps=10, value_steps=20, policy_steps=20)
    agent = pretrain(nav_data, cfg, seed=0, progress=False)
    res = evaluate_interface("nav", agent.as_interface(), make_user("nav"), 10, seed=0)
    assert res["n_episodes"] == 10


def test_short_training_beats_chance(nav_data):
    """Filtered BC with e_eta, a few hundred steps: far above a uniformly random interface."""

    class RandomInterface:
        kind, version = "random", "1"

        def __init__(self):
            self.rng = np.random.default_rng(0)

        def reset(self, n):
            self.n = n

        def act(self, states, commands):
            return self.rng.integers(0, 4, self.n)

    user = make_user("nav", "scripted")  # the user nav_data was collected with
    chance = evaluate_interface("nav", RandomInterface(), user, 200, seed=3)["success_rate"]
    cfg = make_config(
        "nav",
        "filtered_bc",
        "tiny",
        encoder_steps=800,
        policy_steps=800,
        lr=1e-3,
        policy_batch_trajectories=8,
    )
    agent = pretrain(nav_data, cfg, seed=0, progress=False)
    got = evaluate_interface("nav", agent.as_interface(), user, 200, seed=3)["success_rate"]
    assert got > chance + 0.2, (got, chance)


def test_prefix_sum_history_posterior_matches_windows(nav_data):
    """The trajectory-batched e_eta (prefix sums) gives the same posteriors as explicit windows."""
    from interface.orbit.data import TrajectoryTensors
    from interface.orbit.pretrain import history_posteriors_prefix

    cfg = make_config("nav", "orbit", "tiny")
    agent = OrbitAgent(cfg).eval()
    data = TrajectoryTensors.from_dataset(nav_data, cfg)
    traj = torch.tensor([0, 3, 5])
    for window in (3, 30, 250):
        mu, std = history_posteriors_prefix(agent, data, traj, window)
        for r, b in enumerate(traj.tolist()):
            t = torch.arange(int(data.lengths[b]))
            ws, wx, mask = data.windows(torch.full_like(t, b), t, window)
            with torch.no_grad():
                m2, s2 = agent.hist_encoder(ws, wx, mask)
            assert torch.allclose(mu[r, : len(t)].detach(), m2, atol=1e-4)
            assert torch.allclose(std[r, : len(t)].detach(), s2, atol=1e-4)


def test_pushing_pretrain_uses_discriminator(tmp_path):
    """Pushing preset: halves weighting, NDA on positives, success/failure discriminator (App.
    C)."""
    import json

    user = make_user("pushing", "scripted", 0)
    data = collect_offline("pushing", [user], n_interfaces=1, episodes_per=12, seed=0)
    cfg = make_config(
        "pushing",
        "orbit",
        "tiny",
        encoder_steps=4,
        value_steps=4,
        policy_steps=4,
        log_every=1,
        traj_gru_hidden=32,
        hist_hidden2=32,
    )
    assert cfg.use_discriminator and cfg.rpe_weighting == "halves" and cfg.n_actions == 8
    agent = pretrain(data, cfg, seed=0, log_path=tmp_path / "log.jsonl", progress=False)
    recs = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    enc = [r for r in recs if r["stage"] == "encoder"]
    assert enc and all("disc" in r and "confusion" in r for r in enc)
    assert hasattr(agent, "discriminator")


@pytest.mark.parametrize("hidden,steps,n_seq", [(5, 11, 4), (64, 60, 4), (64, 40, 15), (130, 9, 4)])
def test_packed_gru_matches_nn_gru(hidden, steps, n_seq):
    """The trajectory encoder's GRU over packed real steps (compiled loops; nn.GRU above
    COMPILED_GRU_MAX_HIDDEN) gives nn.GRU's outputs and gradients (nn.GRU in float64 as the
    reference) on every real step. 15 sequences of falling lengths run the recurrent product
    through BLAS (>= SMALL_MM_ROWS still running), then the blocked loop and its remainder."""
    from interface.orbit.gru_kernels import SMALL_MM_ROWS
    from interface.orbit.networks import COMPILED_GRU_MAX_HIDDEN, packed_gru

    assert (hidden <= COMPILED_GRU_MAX_HIDDEN) == (hidden < 100)  # both paths are covered
    assert n_seq == 4 or n_seq > SMALL_MM_ROWS

    torch.manual_seed(0)
    gru = torch.nn.GRU(7, hidden, batch_first=True)
    ref_gru = torch.nn.GRU(7, hidden, batch_first=True).double()
    ref_gru.load_state_dict(gru.state_dict())
    if n_seq == 4:
        lengths = torch.tensor([steps, 1, steps // 2, steps - 1])
    else:
        lengths = torch.linspace(steps, 1, n_seq).round().long()
    valid = torch.arange(steps)[None, :] < lengths[:, None]
    x = torch.randn(n_seq, steps, 7)
    w = torch.randn(n_seq, steps, hidden)
    x64 = x.double().requires_grad_(True)
    out_ref, _ = ref_gru(x64)
    (out_ref * w.double() * valid[..., None]).sum().backward()
    x32 = x.clone().requires_grad_(True)
    out = packed_gru(gru, x32[valid], lengths)
    (out * w[valid]).sum().backward()
    assert torch.allclose(out, out_ref[valid].float(), atol=1e-5)
    grads = [x32.grad] + [p.grad for p in gru.parameters()]
    refs = [x64.grad] + [p.grad for p in ref_gru.parameters()]
    for g, r in zip(grads, refs, strict=True):
        assert g is not None and torch.allclose(g.double(), r, atol=1e-4, rtol=1e-4), (
            (g - r).abs().max()
        )


def test_ablation_table_shows_spread_only_with_several_seeds():
    from interface.orbit.experiments import aggregate, table_markdown

    cells = {
        "orbit": [
            {"success_rate": 0.9, "mean_length": 70.0},
            {"success_rate": 0.8, "mean_length": 80.0},
        ],
        "no_nda": [{"success_rate": 0.5, "mean_length": 120.0}],
    }
    md = table_markdown(aggregate(cells), {"orbit": (95.2, 1.0, 66, 2)}, "t", "n")
    assert "| 85.0 ± 5.0 | 75 ± 5 | 2 | 95.2 ± 1.0 | 66 ± 2 | 90.0, 80.0 | no |" in md
    assert "| 50.0 | 120 | 1 | - | - | 50.0 | - |" in md
    # "reproduces" = our mean inside the paper's mean ± std
    near = table_markdown(aggregate(cells), {"orbit": (84.5, 1.0, 66, 2)}, "t", "n")
    assert "| 90.0, 80.0 | **yes** |" in near


def test_ablation_reuses_checkpoints_and_evaluates_action_selection(tmp_path):
    """Eval-only rows read ORBIT's checkpoint; a finished checkpoint is re-evaluated, not
    retrained."""
    import json

    from interface.orbit.experiments import reusable_checkpoint, run_ablation

    with pytest.raises(FileNotFoundError, match="run variant 'orbit'"):
        run_ablation("nav", "tiny", [0], tmp_path, ["orbit_greedy"], episodes=10, progress=False)
    # listed before "orbit" on purpose: run_ablation must still train ORBIT first
    run_ablation(
        "nav", "tiny", [0], tmp_path, ["orbit_greedy", "orbit"], episodes=20, progress=False
    )
    trained = json.loads((tmp_path / "cells" / "orbit_seed0.json").read_text())
    greedy = json.loads((tmp_path / "cells" / "orbit_greedy_seed0.json").read_text())
    assert trained["greedy"] is False and "checkpoint_reused" not in trained
    assert greedy["greedy"] is True and greedy["evaluated_checkpoint"] == "orbit_seed0.pt"
    log_lines = (tmp_path / "logs" / "orbit_seed0.jsonl").read_text().count("\n")

    (tmp_path / "cells" / "orbit_seed0.json").unlink()
    result = run_ablation("nav", "tiny", [0], tmp_path, ["orbit"], episodes=20, progress=False)
    again = json.loads((tmp_path / "cells" / "orbit_seed0.json").read_text())
    assert again["checkpoint_reused"] == "orbit_seed0.pt"
    assert again["success_rate"] == trained["success_rate"]  # same weights, same evaluation seed
    assert (tmp_path / "logs" / "orbit_seed0.jsonl").read_text().count(
        "\n"
    ) == log_lines  # no training
    assert set(result["results"]) == {"orbit", "orbit_greedy"}

    ckpt = tmp_path / "ckpt" / "orbit_seed0.pt"
    ppo = {"user": "ppo"}  # the user that made the training data is part of the training setting
    greedy = make_config("nav", "orbit", "tiny", greedy=True, extra=ppo)
    assert reusable_checkpoint(ckpt, greedy).cfg.greedy is True
    assert (
        reusable_checkpoint(ckpt, make_config("nav", "orbit", "tiny", lr=1e-2, extra=ppo)) is None
    )
    scripted = make_config("nav", "orbit", "tiny", extra={"user": "scripted"})
    assert reusable_checkpoint(ckpt, scripted) is None
    # a folder holds one setting: another user's cells are refused, not mixed in
    with pytest.raises(ValueError, match="another setting"):
        run_ablation(
            "nav", "tiny", [0], tmp_path, ["orbit"], 20, progress=False, user_kind="scripted"
        )


@pytest.mark.parametrize("p,short_draws", [(0.01, False), (0.1, False), (0.5, False), (0.1, True)])
def test_sparse_dropout_is_bernoulli_dropout(p, short_draws):
    """Same law as nn.Dropout: each element zeroed independently with probability p, the rest
    scaled by 1/(1-p), gradients masked alike; identity in eval mode."""
    from interface.orbit.networks import SparseDropout

    drop = SparseDropout(p)
    if short_draws:  # run out of gaps every few elements, to exercise the 'draw more' loop
        drop.gaps_per_draw = lambda n: 3
    torch.manual_seed(0)
    x = torch.full((400, 500), 2.0, requires_grad=True)
    y = drop(x)
    zero = y == 0
    n = zero.numel()
    sd = (p * (1 - p) / n) ** 0.5
    assert abs(zero.float().mean().item() - p) < 5 * sd
    assert torch.allclose(y[~zero], torch.tensor(2.0 / (1 - p)))
    # independence: neighbours both dropped at rate p^2
    flat = zero.reshape(-1)
    both = (flat[1:] & flat[:-1]).float().mean().item()
    assert abs(both - p * p) < 5 * (p * p * (1 - p * p) / n) ** 0.5
    # every position, the first and last included, is dropped at rate p
    small = torch.ones(3, 4)
    rate = torch.stack([drop(small) == 0 for _ in range(3000)]).float().mean(0)
    assert (rate - p).abs().max() < 5 * (p * (1 - p) / 3000) ** 0.5
    y.sum().backward()
    assert torch.equal(x.grad == 0, zero) and torch.allclose(
        x.grad[~zero], torch.tensor(1 / (1 - p))
    )
    drop.eval()
    assert drop(x) is x


def test_trajectory_encoder_training_path_matches_its_eval_path():
    """The packed training forward (compiled GRU, real steps only) gives the plain nn.GRU
    forward's mu, std and last hidden state on every real step."""
    from interface.orbit.networks import TrajectoryEncoder

    torch.manual_seed(0)
    cfg = make_config("nav", "orbit", "tiny")
    enc = TrajectoryEncoder(cfg)
    lengths = torch.tensor([9, 1, 5])
    s, x, r = (
        torch.randn(3, 9, cfg.state_dim),
        torch.randn(3, 9, cfg.command_dim),
        torch.rand(3, 9).round(),
    )
    mu, std, h = enc(s, x, r, lengths=lengths)
    with torch.no_grad():
        mu_ref, std_ref, _ = enc(s, x, r)
        for b, n in enumerate(lengths.tolist()):  # last hidden state: run each sequence alone
            _, _, h_ref = enc(s[b : b + 1, :n], x[b : b + 1, :n], r[b : b + 1, :n])
            assert torch.allclose(h[0, b], h_ref[0, 0], atol=1e-5)
    valid = torch.arange(9)[None, :] < lengths[:, None]
    assert torch.allclose(mu[valid], mu_ref[valid], atol=1e-5) and torch.allclose(
        std[valid], std_ref[valid], atol=1e-5
    )


def test_q_network_loads_checkpoints_with_separate_twin_heads():
    """State dicts written before the twin Q heads became one ensemble still load, and give
    the outputs of the two separate MLPs they came from."""
    from interface.orbit.networks import QNetwork, mlp

    torch.manual_seed(0)
    cfg = make_config("nav", "orbit", "tiny")
    q1, q2 = (
        mlp(cfg.state_dim + 2, (cfg.value_hidden,) * 2, cfg.n_actions, cfg.value_dropout)
        for _ in range(2)
    )
    old = {f"q1.{k}": v for k, v in q1.state_dict().items()} | {
        f"q2.{k}": v for k, v in q2.state_dict().items()
    }
    q = QNetwork(cfg, 2)
    q.load_state_dict(old, strict=True)
    q.eval(), q1.eval(), q2.eval()
    s, c = torch.randn(5, cfg.state_dim), torch.randn(5, 2)
    out1, out2 = q(s, c)
    x = torch.cat([s, c], -1)
    assert torch.allclose(out1, q1(x), atol=1e-6) and torch.allclose(out2, q2(x), atol=1e-6)
    assert not torch.allclose(out1, out2)


def test_version_1_checkpoint_keeps_its_awr_meaning(tiny_agent, tmp_path):
    """A format-1 checkpoint was trained with exp(beta2 * A): it loads with that convention;
    a new one records beta2 as a temperature; an unknown version is refused clearly."""
    ck = tiny_agent.checkpoint()
    assert ck["format_version"] == 2 and ck["config"]["beta2_convention"] == "temperature"
    old = dict(ck, format_version=1, config=dict(ck["config"]))
    del old["config"]["beta2_convention"]
    torch.save(old, tmp_path / "v1.pt")
    assert OrbitAgent.load(tmp_path / "v1.pt").cfg.beta2_convention == "inverse_temperature"
    torch.save(dict(ck, format_version=3), tmp_path / "v3.pt")
    with pytest.raises(CheckpointError, match="format version 3 is not supported"):
        OrbitAgent.load(tmp_path / "v3.pt")
