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


def test_a_participant_checkpoint_that_disagrees_with_the_base_on_centring_is_refused(
    tiny, tmp_path
):
    """The study's base checkpoint replaced by one pretrained on centred gaze (or back): the
    participant's fine-tuned weights read the other input, so resuming them is refused, saying
    what to do; their file is left where it is."""
    agent = OrbitAgent.load(tiny[0])
    agent.cfg.extra["centered_commands"] = True
    centred = tmp_path / "centred.pt"
    agent.save(centred)
    own = tmp_path / "p" / "orbit_latest.pt"
    own.parent.mkdir()
    OrbitAgent.load(tiny[0]).save(own)  # fine-tuned earlier from the raw-gaze base
    with ThreadPoolExecutor(1) as pool, pytest.raises(ValueError, match="move the participant"):
        ParticipantPolicy(centred, own, None, False, executor=pool)
    assert own.is_file()
    with ThreadPoolExecutor(1) as pool:  # the same base it came from: resumed
        assert ParticipantPolicy(tiny[0], own, None, False, executor=pool).resumed_from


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
