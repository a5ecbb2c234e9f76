"""Issue 15 items 11 and 13: a fine-tuning worker that dies is respawned with its trainers,
checkpoints are written with a unique fsync'd temporary file, and an unreadable participant
checkpoint falls back to the base one. Real tiny ORBIT agents, a real worker process."""

from __future__ import annotations

import logging
import os
import signal
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from interface.dataset import TrajectoryDataset
from interface.orbit.agent import OrbitAgent
from server.live.finetune import OfflineSource, ParticipantPolicy, ProcessWorker, TrainerCore

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, TrajectoryDataset, list]:
    from interface.directional import DirectionalInterface
    from interface.orbit.config import make_config
    from interface.orbit.pretrain import pretrain
    from interface.rollout import rollout
    from interface.users.command_model import CommandModelConfig
    from interface.users.simulated import SimulatedUser

    rng = np.random.default_rng(0)
    user = SimulatedUser("nav", CommandModelConfig(sigma=1.0, lag_prob=0.75, projection_seed=3))
    iface = DirectionalInterface.calibrate("nav", user, rng, samples_per_direction=10)
    episodes = rollout("nav", iface, user, 6, rng)
    data = TrajectoryDataset.from_episodes(episodes)
    cfg = make_config(
        "nav",
        "orbit",
        "tiny",
        encoder_steps=2,
        value_steps=2,
        policy_steps=2,
        finetune_n=1,
        finetune_m=1,
    )
    agent = pretrain(data, cfg, seed=0, progress=False)
    path = tmp_path_factory.mktemp("ck") / "pretrained.pt"
    agent.save(path)
    return path, data, episodes


def test_checkpoint_writers_never_share_a_temporary_file(tiny, tmp_path):
    """Four threads saving one checkpoint path 5 times each: with one fixed `.tmp` name they
    truncate and rename each other's file (FileNotFoundError, torn files)."""
    agent = OrbitAgent.load(tiny[0])
    target = tmp_path / "ck" / "orbit_latest.pt"
    errors: list[BaseException] = []

    def writer() -> None:
        try:
            for _ in range(5):
                agent.save(target)
        except BaseException as e:  # noqa: BLE001 - collected for the assertion
            errors.append(e)

    threads = [threading.Thread(target=writer) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert OrbitAgent.load(target) is not None
    assert sorted(p.name for p in target.parent.iterdir()) == ["orbit_latest.pt"]


def test_unreadable_participant_checkpoint_falls_back_to_base(tiny, tmp_path, caplog):
    base, data, _ = tiny
    bad = tmp_path / "participant" / "orbit_latest.pt"
    bad.parent.mkdir()
    bad.write_bytes(b"\x80\x02 torn checkpoint" + bytes(50))
    with caplog.at_level(logging.WARNING, logger="orbit.server.finetune"):
        with ThreadPoolExecutor(1) as pool:
            policy = ParticipantPolicy(base, bad, None, finetune=False, executor=pool)
        core = TrainerCore(base, bad, data)
    assert policy.resumed_from is None and policy.updates_done == 0
    assert core.updates_done == 0
    assert "unreadable" in caplog.text and "base checkpoint" in caplog.text


def test_a_checkpoint_trained_on_centred_gaze_is_refused_live(tiny, tmp_path):
    """`orbit recorded --center` trains on calibration-centred features; the live server sends
    raw ones, so acting with such a checkpoint would be silently wrong: refused, saying why."""
    agent = OrbitAgent.load(tiny[0])
    agent.cfg.extra["centered_commands"] = True
    centred = tmp_path / "centred.pt"
    agent.save(centred)
    assert OrbitAgent.load(centred).cfg.extra["centered_commands"] is True
    with ThreadPoolExecutor(1) as pool, pytest.raises(ValueError, match="centred on each"):
        ParticipantPolicy(centred, tmp_path / "p" / "orbit_latest.pt", None, False, executor=pool)


def test_respawned_worker_reinitialises_its_trainers(tiny, tmp_path):
    """SIGKILL the fine-tuning process (the OOM killer would): the next update still works,
    on a fresh process that re-initialised the participant's trainer. Old code answered the
    next update with "worker died" and every later one with a KeyError."""
    base, data, episodes = tiny
    worker = ProcessWorker("0")  # normal priority: the machine may be busy with other work
    try:
        spec = {
            "base_checkpoint": str(base),
            "participant_checkpoint": str(tmp_path / "p" / "orbit_latest.pt"),
            "offline": OfflineSource(dataset=data),
            "online_history": [],
        }
        assert worker.init("study-1/participant-P1", spec)["n_online"] == 0
        first = worker.update("study-1/participant-P1", episodes[0])
        assert first["ok"] and first["index"] == 1
        os.kill(worker._proc.pid, signal.SIGKILL)
        worker._proc.join(10)
        again = worker.update("study-1/participant-P1", episodes[1])
        assert again["ok"], again["error"]
        assert again["index"] == 2  # resumed from the participant checkpoint of update 1
        assert worker.respawns == 1
    finally:
        worker.close()
