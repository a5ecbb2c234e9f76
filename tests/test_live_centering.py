"""Centred gaze in the live study (interface/centering.py): the centre of a calibration, the
store's episodes centred on the calibration each was recorded with, a pretraining job that
centres and marks its checkpoint, fine-tuning that is given centred episodes, and a live ORBIT
episode over the WebSocket that acts on the participant's gaze minus their calibration's centre
while the store keeps the raw features. Real tiny ORBIT agents, a real SQLite file, real JPEG
frames through the gaze pipeline."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_server import (
    AUTH,
    GAZE_FOR,
    Participant,
    jpegs,
    make_client,
    register,
    tiny_protocol,
)

from gaze import testing as frames
from interface.centering import (
    TARGETS_KEY,
    CenteredInterface,
    center_of,
    center_targets,
    is_centered,
)
from interface.dataset import TrajectoryDataset
from interface.orbit.agent import OrbitAgent
from interface.users.recorded import calibration_center
from server.live.finetune import OfflineSource, ParticipantPolicy, ThreadWorker
from server.live.records import StudyRecords
from studies.store import EpisodeStore

torch.set_num_threads(1)
__all__ = ["jpegs"]  # the module fixture, used by name below


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> tuple[Path, Path, list]:
    """(raw checkpoint, centred checkpoint, offline episodes): tiny ORBIT agents."""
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
    steps = dict(encoder_steps=2, value_steps=2, policy_steps=2, finetune_n=1, finetune_m=1)
    d = tmp_path_factory.mktemp("ck")
    raw = pretrain(data, make_config("nav", "orbit", "tiny", **steps), seed=0, progress=False)
    raw.save(d / "raw.pt")
    cfg = make_config("nav", "orbit", "tiny", extra={"centered_commands": True}, **steps)
    centred = pretrain(data, cfg, seed=0, progress=False)
    # Sharpen the tiny policy (2 training steps leave its logits nearly flat): every linear
    # weight of pi and e_eta x 4, so that its actions depend on the gaze it is given and a test
    # below can tell centred from raw gaze by them.
    with torch.no_grad():
        for m in [*centred.policy.modules(), *centred.hist_encoder.modules()]:
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(4.0)
    centred.save(d / "centred.pt")
    return d / "raw.pt", d / "centred.pt", episodes


def seed_calibrated_study(
    db: Path, episodes: list, name: str = "offline", second_targets: tuple[int, ...] = (0, 1, 2, 3)
) -> list[np.ndarray]:
    """An offline study of two sessions, each with its own calibration (unequal samples per
    direction, different offsets) and episodes linked to it as the live server links them.
    second_targets: the target indices the second session's calibration has samples of.
    Returns each session's centre, computed here by hand."""
    from studies.protocol import load_protocol

    centers = []
    with EpisodeStore(f"sqlite:///{db}") as store:
        rec = StudyRecords(store)
        proto = load_protocol("offline_collection")
        study = store.add_study(name, proto.model_dump(mode="json"))
        ref, _ = rec.register_participant(study, "expert", proto)
        for k, half in enumerate((episodes[:3], episodes[3:])):
            sid = store.start_session(
                ref.participant_id, "offline", "directional", study_id=study, meta={"k": k}
            )
            rng = np.random.default_rng(k)
            targets = (0, 1, 2, 3) if k == 0 else second_targets
            labels = np.repeat(targets, [2, 5, 3, 4][: len(targets)])
            feats = rng.normal(3.0 * (k + 1), 1.0, (len(labels), 128)).astype(np.float32)
            cal = store.add_calibration(sid, "directional", {}, feats, None, labels)
            by_hand = np.mean([feats[labels == j].astype(np.float64).mean(0) for j in targets], 0)
            centers.append(by_hand)
            linked = [replace(e, meta={**e.meta, "calibration_id": cal}) for e in half]
            store.add_episodes(linked, sid)
    return centers


def centred_orbit_protocol(**phase) -> dict:
    """A tiny protocol of one fine-tuned ORBIT phase of 1-episode sessions (`phase` overrides
    its fields), with no calibration at the start."""
    spec = {"id": "B", "interface": "orbit", "episodes": 1, "finetune": True, "survey": False}
    return tiny_protocol(max_steps=10, calibrate_at_start=False, phases=[{**spec, **phase}])


def calibrate_and_play_orbit_episode(part: Participant, ws, update_frames: int) -> int:
    """Calibrate, play one ORBIT episode looking at the top, and stream frames until its
    fine-tuning update is in (at most `update_frames`); returns the calibration's id."""
    cal_id = part.calibrate()["calibration_id"]
    part.frame("top")
    ws.send_json({"type": "start"})
    assert part.until("episode_start")["interface"] == "orbit"
    assert part.stream_until("episode_end", lambda: "top")["status"] == "complete"
    upd = part.stream_until("policy", lambda: "top", limit=update_frames, fps=15)
    assert upd["ok"] is True, upd
    return cal_id


def test_the_centre_weighs_each_direction_equally():
    rng = np.random.default_rng(1)
    labels = np.repeat([0, 1, 2, 3], [1, 9, 2, 5])
    x = rng.normal(size=(len(labels), 4)) + labels[:, None] * 10.0
    by_hand = np.mean([x[labels == k].mean(0) for k in range(4)], axis=0)
    np.testing.assert_allclose(center_of(x, labels), by_hand, rtol=1e-6)
    assert not np.allclose(center_of(x, labels), x.mean(0), atol=0.5)  # not the sample mean
    # recorded X2T sessions keep their rule: the cardinal targets 0, 2, 4, 6 of 8
    t8 = np.repeat(np.arange(8), 3)
    x8 = rng.normal(size=(24, 4)) + t8[:, None]
    want = np.mean([x8[t8 == k].mean(0) for k in (0, 2, 4, 6)], axis=0)
    np.testing.assert_allclose(calibration_center(x8, t8), want, rtol=1e-6)
    with pytest.raises(ValueError, match="labels"):
        center_of(x, labels[:-1])


def test_a_centred_interface_acts_on_the_commands_minus_the_centre(assets):
    agent = OrbitAgent.load(assets[1])
    wrapped, plain = agent.as_interface(seed=3), agent.as_interface(seed=3)
    center = np.linspace(-2.0, 2.0, 128).astype(np.float32)
    wrapped_c = CenteredInterface(wrapped, center)
    wrapped_c.reset(2)
    plain.reset(2)
    rng = np.random.default_rng(0)
    for _ in range(8):
        s = rng.normal(size=(2, agent.cfg.state_dim)).astype(np.float32)
        x = rng.normal(2.0, 1.0, (2, 128)).astype(np.float32)
        np.testing.assert_array_equal(wrapped_c.act(s, x), plain.act(s, x - center))
    assert wrapped_c.kind == plain.kind and wrapped_c.version == plain.version
    with pytest.raises(ValueError, match="dim"):
        wrapped_c.act(s, x[:, :64])


def test_stored_episodes_are_centred_on_their_own_calibration(assets, tmp_path):
    episodes = assets[2]
    centers = seed_calibrated_study(tmp_path / "s.db", episodes)
    with EpisodeStore(f"sqlite:///{tmp_path / 's.db'}") as store:
        rec = StudyRecords(store)
        data = store.load_dataset("nav")
        centred = rec.centered_dataset(data)
        for i in range(data.n_episodes):
            n = int(data.lengths[i])
            c = centers[0] if i < 3 else centers[1]
            np.testing.assert_allclose(centred.commands[i, :n], data.commands[i, :n] - c, atol=1e-4)
            assert not centred.commands[i, n:].any(), "padding stays zero"
        eps = rec.centered_episodes(list(store.iter_episodes("nav")))
        np.testing.assert_allclose(
            eps[4].commands, data.commands[4, : eps[4].length] - centers[1], atol=1e-4
        )
        # an episode that names no calibration cannot be centred: said, not guessed
        pid = data.meta[0]["participant_id"]
        store.add_episode(episodes[0], store.start_session(pid, "imported", "directional"))
        with pytest.raises(ValueError, match="no calibration_id"):
            rec.centered_dataset(store.load_dataset("nav"))


def test_the_pretraining_job_centres_and_marks_its_checkpoint(
    assets, tmp_path, monkeypatch, capsys
):
    from server.live import pretrain_job

    db = tmp_path / "s.db"
    seed_calibrated_study(db, assets[2])
    monkeypatch.setenv(pretrain_job.DB_URL_ENV, f"sqlite:///{db}")
    out = tmp_path / "ck.pt"
    args = ["--study", "offline", "--out", str(out), "--scale", "tiny", "--center"]
    assert pretrain_job.main(args) == 0
    assert is_centered(OrbitAgent.load(out).cfg)
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["centered_commands"] is True
    four = ("bottom", "left", "right", "top")  # what the seeded calibrations have samples of
    assert (
        center_targets(OrbitAgent.load(out).cfg) == four and tuple(info["center_targets"]) == four
    )
    assert pretrain_job.main([*args[:3], str(tmp_path / "raw.pt"), "--scale", "tiny"]) == 0
    assert not is_centered(OrbitAgent.load(tmp_path / "raw.pt").cfg)
    # a study whose episodes carry no calibration: a clear error, no checkpoint
    from test_server import seed_offline_study

    db2 = tmp_path / "bare.db"
    seed_offline_study(db2, assets[2])  # episodes as simulated: no calibration linked
    monkeypatch.setenv(pretrain_job.DB_URL_ENV, f"sqlite:///{db2}")
    capsys.readouterr()
    assert pretrain_job.main([*args[:3], str(tmp_path / "no.pt"), "--center"]) == 2
    assert "no calibration_id" in capsys.readouterr().err
    assert not (tmp_path / "no.pt").exists()
    # calibrations over different targets (the second session's over left and right only):
    # their centres are different points, so the job refuses to centre on them
    db3 = tmp_path / "mixed.db"
    seed_calibrated_study(db3, assets[2], second_targets=(0, 2))
    monkeypatch.setenv(pretrain_job.DB_URL_ENV, f"sqlite:///{db3}")
    assert pretrain_job.main([*args[:3], str(tmp_path / "mixed.pt"), "--center"]) == 2
    assert "different targets" in capsys.readouterr().err
    assert not (tmp_path / "mixed.pt").exists()
    # a study with no episodes at all: said so, not a numpy error
    with EpisodeStore(f"sqlite:///{db3}") as store:
        store.add_study("empty", {})
    assert pretrain_job.main(["--study", "empty", "--out", str(tmp_path / "e.pt"), "--center"]) == 2
    assert "no complete episodes" in capsys.readouterr().err


def test_a_protocol_calibrating_on_other_targets_than_the_checkpoints_centres_is_flagged(
    tmp_path, assets
):
    """A centred checkpoint whose centres were taken over the four targets, in a study that
    calibrates on left and right only: the experimenter is told before any participant reaches
    an ORBIT phase. The same protocol on four targets, and a checkpoint that recorded no
    targets (older ones), are not flagged."""
    _, centred_ck, episodes = assets
    agent = OrbitAgent.load(centred_ck)
    agent.cfg = replace(
        agent.cfg, extra={**agent.cfg.extra, TARGETS_KEY: ["left", "right", "top", "bottom"]}
    )
    four_ck = tmp_path / "four.pt"
    agent.save(four_ck)
    cases = [
        (four_ck, ["left", "right"], "calibrates on left, right"),
        (four_ck, ["left", "right", "top", "bottom"], None),
        (centred_ck, ["left", "right"], None),
    ]
    for k, (ck, directions, problem) in enumerate(cases):
        (tmp_path / str(k)).mkdir()
        seed_calibrated_study(tmp_path / str(k) / "study.db", episodes)
        proto = tiny_protocol(
            calibration={"frames_per_target": 3, "settle_s": 0.0, "directions": directions}
        )
        with make_client(tmp_path / str(k), ck) as client:
            sid = client.post(
                "/api/studies", json={"name": "us", "protocol": proto}, headers=AUTH
            ).json()["id"]
            ctx = client.app.state.ctx
            got = ctx.policy_problem(sid, ctx.records.study_protocol(sid))
            assert (got is None) if problem is None else (problem in got), (k, got)


def test_fine_tuning_a_centred_policy_is_given_centred_episodes(assets, tmp_path):
    raw_ck, centred_ck, episodes = assets
    db = tmp_path / "s.db"
    centers = seed_calibrated_study(db, episodes)
    url = f"sqlite:///{db}"
    with EpisodeStore(url) as store:
        rec = StudyRecords(store)
        history = list(store.iter_episodes("nav"))[3:5]  # recorded with the second calibration
        raw_offline = store.load_dataset("nav")
        centre = rec.centered_episodes
        worker = ThreadWorker()
        with ThreadPoolExecutor(1) as pool:

            def policy(ck: Path, key: str, offline, **kw) -> ParticipantPolicy:
                own = tmp_path / key / "orbit_latest.pt"
                return ParticipantPolicy(ck, own, offline, True, pool, worker=worker, key=key, **kw)

            from_store = OfflineSource(db_url=url, study="offline")
            p = policy(centred_ck, "p", from_store, online_history=history, centering=centre)
            assert p.centered
            core = worker._trainers["p"]
            np.testing.assert_allclose(
                core._online[0].commands, history[0].commands - centers[1], atol=1e-4
            )
            n0 = int(raw_offline.lengths[0])
            np.testing.assert_allclose(
                core._offline.commands[0, :n0],
                raw_offline.commands[0, :n0] - centers[0],
                atol=1e-4,
            )
            with pytest.raises(ValueError, match="centre"):
                policy(centred_ck, "q", from_store)  # nothing to centre the history with
            with pytest.raises(ValueError, match="study in the store"):
                policy(centred_ck, "r", raw_offline, centering=centre)
            # a raw policy is handed the stored features as they are
            plain = policy(raw_ck, "s", from_store, online_history=history, centering=centre)
            assert not plain.centered
            np.testing.assert_array_equal(
                worker._trainers["s"]._online[0].commands, history[0].commands
            )
            # an earlier episode with no calibration linked is left out, not a blocker
            unlinked = replace(history[0], meta={"episode_id": 99})
            kept = centre([unlinked, history[1]])
            assert [e.meta["episode_id"] for e in kept] == [history[1].meta["episode_id"]]


def test_a_live_orbit_episode_acts_on_gaze_centred_on_the_participants_calibration(
    tmp_path, jpegs, assets
):
    """Calibrate over the WebSocket, then one fine-tuned ORBIT episode with a centred policy.
    The store keeps the raw features and links the episode to the calibration; replaying the
    stored raw commands minus that calibration's centre through a fresh copy of the policy gives
    the episode's actions, and the fine-tuning update succeeds."""
    _, centred_ck, episodes = assets
    seed_calibrated_study(tmp_path / "study.db", episodes)
    # no calibration in the protocol: the centred policy asks for one itself
    proto = centred_orbit_protocol(calibrate="never")
    # the fine-tuner in a thread of this process, so that the test can see what it trained on
    with make_client(tmp_path, centred_ck, finetune_process=False) as client:
        p = register(client, proto)
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            part = Participant(ws, jpegs)
            assert part.until("progress")["stage"] == "ready"
            ws.send_json({"type": "start"})
            assert part.until("error")["code"] == "needs_calibration"
            ws.send_json({"type": "hello"})  # what the page does after that error
            assert part.until("progress")["stage"] == "calibrate"
            cal_id = calibrate_and_play_orbit_episode(part, ws, update_frames=1500)
        core = client.app.state.ctx.finetune_worker._trainers["study-2/participant-P01"]
        (trained_on,) = core._online
    with EpisodeStore(f"sqlite:///{tmp_path / 'study.db'}") as store:
        rec = StudyRecords(store)
        (ep,) = [e for e in store.iter_episodes("nav") if e.meta.get("participant") == "P01"]
        assert ep.meta["calibration_id"] == cal_id
        center = rec.calibration_center(cal_id)
        assert np.abs(center).max() > 0.1

        def replay(iface) -> list[int]:
            iface.reset(1)
            steps = zip(ep.states, ep.commands, strict=True)
            return [int(iface.act(s[None], x[None])[0]) for s, x in steps]

        agent = OrbitAgent.load(centred_ck)
        assert replay(CenteredInterface(agent.as_interface(), center)) == ep.actions.tolist()
        assert replay(agent.as_interface()) != ep.actions.tolist(), "raw gaze acts otherwise"
    tuned = OrbitAgent.load(tmp_path / "runs" / "study-2" / "participant-P01" / "orbit_latest.pt")
    assert is_centered(tuned.cfg) and tuned.meta["finetune_updates"] == 1
    # what the fine-tuner trained on: the episode centred on that calibration
    np.testing.assert_allclose(trained_on.commands, ep.commands - center, atol=1e-5)


def test_pretraining_from_the_api_passes_center(tmp_path, assets):
    """The experimenter page's checkbox reaches the job's command line."""
    seed_calibrated_study(tmp_path / "study.db", assets[2])
    with make_client(tmp_path, None) as client:
        sid = client.post(
            "/api/studies", json={"name": "us", "protocol": tiny_protocol()}, headers=AUTH
        ).json()["id"]
        r = client.post(
            f"/api/studies/{sid}/pretrain", json={"scale": "tiny", "center": True}, headers=AUTH
        )
        assert r.status_code == 202, r.text
        job = client.app.state.jobs.jobs[r.json()["id"]]
        assert "--center" in job.args
        job.proc.wait(timeout=240)
        assert is_centered(OrbitAgent.load(job.out_path).cfg), job.tail()


def test_a_centred_checkpoint_with_npz_offline_data_is_flagged_to_the_experimenter(
    tmp_path, assets
):
    """Fine-tuning a centred policy needs calibrations for its offline data, which an .npz
    lacks: the study's policy problem says so before any participant reaches an ORBIT phase."""
    raw_ck, centred_ck, episodes = assets
    npz = tmp_path / "offline.npz"
    TrajectoryDataset.from_episodes(episodes).save_npz(npz)
    proto = tiny_protocol(offline_study=None)
    for ck, problem in ((centred_ck, "carries no calibrations"), (raw_ck, None)):
        (tmp_path / ck.stem).mkdir()
        with make_client(tmp_path / ck.stem, ck, offline_npz=npz) as client:
            sid = client.post(
                "/api/studies", json={"name": "us", "protocol": proto}, headers=AUTH
            ).json()["id"]
            ctx = client.app.state.ctx
            got = ctx.policy_problem(sid, ctx.records.study_protocol(sid))
            assert (got is None) if problem is None else (problem in got), got


def test_a_recalibration_between_sessions_recentres_the_next_episode(tmp_path, jpegs, assets):
    """Two sessions of a centred ORBIT phase with a fresh calibration before each, the second
    with the head elsewhere (another centre). Each episode is linked to the calibration in
    effect, its actions replay from the stored raw gaze minus that calibration's centre, and the
    fine-tuner is given it centred on that calibration, not on the earlier one."""
    _, centred_ck, episodes = assets
    seed_calibrated_study(tmp_path / "study.db", episodes)
    moved = {  # the same gaze targets with the head moved and turned: other features
        d: frames.jpeg(dx=-30, dy=14, gaze=g, noise=2.0, seed=10 + i)
        for i, (d, g) in enumerate(GAZE_FOR.items())
    }
    proto = centred_orbit_protocol(sessions=2, calibrate="each_session")
    cal_ids, run_dir = [], tmp_path / "runs" / "study-2" / "participant-P01"
    once_tuned = tmp_path / "once_tuned.pt"  # what drove the second episode
    # the fine-tuner in a thread of this process, so that the test can see what it trained on
    with make_client(tmp_path, centred_ck, finetune_process=False) as client:
        p = register(client, proto)
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            for looks in (jpegs, moved):
                part = Participant(ws, looks)
                assert part.until("progress")["stage"] == "calibrate"
                cal_ids.append(calibrate_and_play_orbit_episode(part, ws, update_frames=3000))
                if not once_tuned.exists():
                    once_tuned.write_bytes((run_dir / "orbit_latest.pt").read_bytes())
                ws.send_json({"type": "hello"})  # the page asks where it stands next
        trained_on = client.app.state.ctx.finetune_worker._trainers[
            "study-2/participant-P01"
        ]._online
    assert cal_ids[0] != cal_ids[1]
    with EpisodeStore(f"sqlite:///{tmp_path / 'study.db'}") as store:
        rec = StudyRecords(store)
        eps = sorted(
            (e for e in store.iter_episodes("nav") if e.meta.get("participant") == "P01"),
            key=lambda e: e.meta["episode_id"],
        )
        assert [e.meta["calibration_id"] for e in eps] == cal_ids
        centers = [rec.calibration_center(c) for c in cal_ids]
        assert np.abs(centers[0] - centers[1]).max() > 0.1, "the second calibration moved"

    def replay(ck: Path, ep, center, gen_state=None) -> tuple[list[int], torch.Tensor]:
        """ep's actions from the policy in `ck` on its commands minus `center`, and the action
        sampler's state after them. gen_state: the sampler's state to start from (the server's
        interface samples on from one episode to the next)."""
        inner = OrbitAgent.load(ck).as_interface()
        if gen_state is not None:
            inner.gen.set_state(gen_state)
        iface = CenteredInterface(inner, center)
        iface.reset(1)
        steps = zip(ep.states, ep.commands, strict=True)
        return [int(iface.act(s[None], x[None])[0]) for s, x in steps], inner.gen.get_state()

    # the first episode ran on the pretrained policy, the second on the once-tuned one
    first, after_first = replay(centred_ck, eps[0], centers[0])
    assert first == eps[0].actions.tolist()
    assert replay(once_tuned, eps[1], centers[1], after_first)[0] == eps[1].actions.tolist()
    # what the fine-tuner was given: each episode minus its own calibration's centre (the
    # sampled actions above cannot tell the centres apart reliably; these commands can)
    assert len(trained_on) == 2
    for k, (ep, learnt) in enumerate(zip(eps, trained_on, strict=True)):
        np.testing.assert_allclose(learnt.commands, ep.commands - centers[k], atol=1e-5)
        assert np.abs(learnt.commands - (ep.commands - centers[1 - k])).max() > 0.1
    tuned = OrbitAgent.load(run_dir / "orbit_latest.pt")
    assert is_centered(tuned.cfg) and tuned.meta["finetune_updates"] == 2
