"""The compiled stage-1 step (interface/orbit/encoder_kernel.py) against torch autograd.

The kernel takes its random numbers from the same generator in the same order as
`pretrain.encoder_loss`, so `train_trajectory_encoder(fused=True)` and the torch path are the
same run: the same losses and terms at every step and the same weights after them, for both
RPE weightings, with and without NDA. Which configurations take the kernel by default is
checked too (the lander's dropout and 512-unit GRU stay on torch).
"""

from __future__ import annotations

import copy
import importlib

import pytest
import torch

from interface.orbit import OrbitAgent, make_config
from interface.orbit import encoder_kernel as EK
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


def stage1(nav_data, fused: bool | None, **over):
    cfg = make_config("nav", "orbit", "tiny", log_every=1, encoder_steps=12, **over)
    tt = TrajectoryTensors.from_dataset(nav_data, cfg)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    log = ListLog()
    P.train_trajectory_encoder(agent, tt, cfg, torch.Generator().manual_seed(3), log, False, fused)
    return agent, log.rows, cfg


@pytest.mark.parametrize("weighting", ["thirds", "halves"])
@pytest.mark.parametrize("use_nda", [True, False])
def test_fused_stage1_equals_torch(nav_data, weighting, use_nda):
    a, rows_a, cfg = stage1(nav_data, True, rpe_weighting=weighting, use_nda=use_nda)
    b, rows_b, _ = stage1(nav_data, False, rpe_weighting=weighting, use_nda=use_nda)
    assert len(rows_a) == len(rows_b) == cfg.encoder_steps
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert ra.keys() == rb.keys()
        for key in rb:
            assert ra[key] == pytest.approx(rb[key], rel=1e-4, abs=1e-6), key
    fresh = OrbitAgent(cfg)
    moved = 0.0
    for module in ("traj_encoder", "decoder"):
        pairs = zip(
            getattr(a, module).named_parameters(),
            getattr(b, module).parameters(),
            getattr(fresh, module).parameters(),
            strict=True,
        )
        for (name, pa), pb, p0 in pairs:
            # 1e-5 is 1 % of one Adam step at lr 1e-3: where a gradient element is ~0, float32
            # rounding can flip its sign, and Adam's normalised step then differs by ~lr
            assert torch.allclose(pa, pb, atol=1e-5), f"{module}.{name}"
            moved = max(moved, (pa - p0).abs().max().item())
    assert moved > 1e-3  # the weights did train


def test_fused_stage1_is_the_nav_default(nav_data):
    a, rows_a, _ = stage1(nav_data, None)
    b, rows_b, _ = stage1(nav_data, True)
    assert rows_a == rows_b
    for pa, pb in zip(a.traj_encoder.parameters(), b.traj_encoder.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_kernel_refuses_what_it_does_not_compute(nav_data):
    nav = make_config("nav", "orbit", "paper")
    tt = TrajectoryTensors.from_dataset(nav_data, nav)
    assert EK.supports(nav, tt)
    lander = make_config("lander", "orbit", "paper")  # dropout 0.5 in e_phi, H = 512
    assert lander.traj_dropout > 0 and not EK.supports(lander, tt)
    for over in (dict(traj_dropout=0.1), dict(rpe_pairs_per_step=0), dict(traj_gru_hidden=256)):
        assert not EK.supports(make_config("nav", "orbit", "paper", **over), tt), over
    assert not EK.supports(nav, copy.copy(tt).to("meta"))


def test_gru_halves_on_two_threads_give_the_same_step(nav_data):
    """With 2+ threads the GRU's sequences run in two halves at once; each half's rows are its
    own, so the step is the same as running the whole batch in one thread."""
    cfg = make_config("nav", "orbit", "tiny", encoder_steps=12)
    tt = TrajectoryTensors.from_dataset(nav_data, cfg)
    agents = []
    for threads in (1, 2):
        torch.manual_seed(0)
        agent = OrbitAgent(cfg)
        step = EK.FusedEncoderStep(agent.traj_encoder, agent.decoder, tt, cfg, threads=threads)
        assert (step.pool is None) == (threads == 1)
        gen = torch.Generator().manual_seed(3)
        logs = [step(gen, 1e-3) for _ in range(cfg.encoder_steps)]
        agents.append((agent, logs))
        step.close()
        assert step.pool is None
    (a, logs_a), (b, logs_b) = agents
    assert logs_a == logs_b
    for pa, pb in zip(a.traj_encoder.parameters(), b.traj_encoder.parameters(), strict=True):
        assert torch.equal(pa, pb)
