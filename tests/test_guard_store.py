"""The fine-tuning guard's swaps in the store (table policy_events): round trip, an older store
file gaining the table, the live trainer reporting a real swap that lands in the store and
surviving a restart, the experimenter API and the monitor's panel."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
import torch
from fastapi.testclient import TestClient
from flippable_user import GUARD_AGENT, flippable_user

from interface.orbit.agent import OrbitAgent
from interface.orbit.experiments import collect_offline
from interface.orbit.guard import GuardConfig, GuardEvent
from interface.rollout import rollout
from server.app import create_app
from server.live.finetune import TrainerCore
from server.live.records import StudyRecords
from server.monitor.app import guard_markdown
from server.settings import Settings
from studies.store import EpisodeStore, StoreError

EVENT = GuardEvent(
    kind="swap_back",
    episode=41,
    window_successes=9,
    window_episodes=30,
    champion_successes=24,
    champion_episodes=30,
    p_value=1.2e-4,
    champion_episode=33,
    consecutive_swaps=1,
).to_dict()


def test_policy_events_round_trip(store):
    pid = store.add_participant("human", "P07")
    other = store.add_participant("human", "P08")
    sid = store.start_session(pid, "B", "orbit")
    first = store.add_policy_event(pid, "swap_back", 41, EVENT, sid)
    store.add_policy_event(other, "freeze", 80, {**EVENT, "kind": "freeze"})
    rows = store.policy_events(pid)
    assert [r["id"] for r in rows] == [first]
    (r,) = rows
    assert (r["participant_label"], r["session_id"], r["kind"], r["online_episode"]) == (
        "P07",
        sid,
        "swap_back",
        41,
    )
    assert r["details"] == EVENT and r["created_at"]
    assert [r["kind"] for r in store.policy_events()] == ["swap_back", "freeze"]
    assert len(store.policy_events(participant_ids=[pid, other])) == 2
    with pytest.raises(StoreError, match="policy event kind"):
        store.add_policy_event(pid, "promote", 1)
    with pytest.raises(StoreError):
        store.add_policy_event(9999, "swap_back", 1)


def test_an_older_store_file_gains_the_table_and_keeps_its_rows(tmp_path):
    db = tmp_path / "old.db"
    with EpisodeStore(db) as s:
        pid = s.add_participant("human", "P01")
    con = sqlite3.connect(db)  # as written by the code before policy_events existed
    con.execute("DROP TABLE policy_events")
    con.commit()
    con.close()
    with EpisodeStore(db) as s:
        assert "policy_events" in sa.inspect(s.engine).get_table_names()
        assert s.schema_version == 1
        assert s.get_or_add_participant("human", "P01") == pid
        s.add_policy_event(pid, "swap_back", 41, EVENT)
        assert len(s.policy_events(pid)) == 1


def test_the_live_trainer_reports_a_real_swap_the_store_keeps_and_a_restart_keeps_the_guard(
    tmp_path,
):
    """TrainerCore (the live server's fine-tuning side) on the scripted collapse: the update
    after which the guard swaps back returns the event, the session's store call files it, the
    staged weights are the champion's, and a restarted trainer goes on with the same guard."""
    torch.set_num_threads(1)
    user, intent = flippable_user()
    offline = collect_offline("nav", [user], 1, 16, 0)
    guard = GuardConfig(window=6, alpha=0.01, max_swaps=2)
    part_ck = tmp_path / "participant-P1" / "orbit_latest.pt"
    core = TrainerCore(GUARD_AGENT, part_ck, offline, guard=guard)
    live = OrbitAgent.load(GUARD_AGENT).as_interface()
    rng = np.random.default_rng(7)
    db = f"sqlite:///{tmp_path / 'live.db'}"
    results = []
    with EpisodeStore(db) as store:
        pid = store.add_participant("human", "P1")
        sid = store.start_session(pid, "B", "orbit")
        records = StudyRecords(store)
        for k in range(20):
            intent.flipped = k >= 8
            ep = rollout("nav", live, user, 1, rng)[0]
            res = core.update(ep)
            assert res["ok"], res["error"]
            live.load_policy_state_dict(res["policy_state_dict"])
            results.append(res)
            if res["guard_event"] is not None:
                records.log_guard_event(pid, res["guard_event"], sid)
            if res["guard_event"] is not None:
                break
        swap = results[-1]
        assert swap["guard_event"]["kind"] == "swap_back", [r["guard"] for r in results]
        champ = core.finetuner.guard.champion["agent"]
        assert all(torch.equal(v, champ[k]) for k, v in swap["policy_state_dict"].items())
        (row,) = store.policy_events(pid)
        assert row["session_id"] == sid and row["kind"] == "swap_back"
        assert row["details"] == swap["guard_event"]
        assert swap["guard"]["swaps"] == 1 and row["online_episode"] == len(results)
    # a restart (a new trainer from the participant's checkpoint) keeps the guard's record
    again = TrainerCore(GUARD_AGENT, part_ck, offline, guard=guard)
    assert again.guard_status() == swap["guard"]
    g0, g1 = core.finetuner.guard, again.finetuner.guard
    assert all(torch.equal(v, g0.champion["agent"][k]) for k, v in g1.champion["agent"].items())
    # and without a guard nothing of it is reported
    plain = TrainerCore(GUARD_AGENT, tmp_path / "plain" / "orbit_latest.pt", offline)
    res = plain.update(rollout("nav", live, user, 1, rng)[0])
    assert res["guard"] is None and res["guard_event"] is None


def test_experimenter_api_lists_the_studys_guard_events_and_the_monitor_shows_them(tmp_path):
    s = Settings(
        db_url=f"sqlite:///{tmp_path / 'lab.db'}",
        token="guard-token-0123",
        runs_dir=tmp_path / "runs",
        finetune_process=False,
    )
    auth = {"Authorization": "Bearer guard-token-0123"}
    proto = {
        "name": "guard_api",
        "phases": [{"id": "A", "interface": "directional", "episodes": 1, "survey": False}],
    }
    with TestClient(create_app(s)) as client:
        sid = client.post(
            "/api/studies", json={"name": "g", "protocol": proto}, headers=auth
        ).json()["id"]
        pid = client.post(
            f"/api/studies/{sid}/participants", json={"code": "P7"}, headers=auth
        ).json()["participant_id"]
        with EpisodeStore(s.db_url) as store:
            outsider = store.add_participant("human", "elsewhere")
            store.add_policy_event(outsider, "swap_back", 3, EVENT)
            store.add_policy_event(pid, "freeze", 41, {**EVENT, "kind": "freeze"})
            events = store.policy_events()
        r = client.get(f"/api/studies/{sid}/policy-events", headers=auth)
        assert r.status_code == 200, r.text
        (row,) = r.json()  # only this study's participants
        assert (row["code"], row["kind"], row["online_episode"]) == ("P7", "freeze", 41)
        assert client.get(f"/api/studies/{sid}/policy-events").status_code == 401
        assert client.get("/api/studies/999/policy-events", headers=auth).status_code == 404
    text = guard_markdown(events)
    assert "**P7**: swap back + freeze at online episode 41" in text
    assert "9/30 vs best 24/30" in text and text.index("P7") < text.index("elsewhere")
    assert "no swap back" in guard_markdown([])


def test_web_page_shows_the_guard(tmp_path):
    web = Path(__file__).resolve().parents[1] / "web"
    html, js = (web / "experimenter.html").read_text(), (web / "experimenter.js").read_text()
    assert 'id="guardEvents"' in html
    assert "/policy-events" in js and "guardText(g)" in js


def test_the_running_monitor_shows_new_guard_events(tmp_path):
    pytest.importorskip("viser")
    from server.monitor.app import Monitor, MonitorConfig

    db = tmp_path / "mon.db"
    with EpisodeStore(db) as store:
        pid = store.add_participant("human", "P3")
    mon = Monitor(MonitorConfig(db_url=str(db), port=0, poll_s=60.0)).start()
    try:
        assert "no swap back" in mon._guard_note.content
        with EpisodeStore(db) as store:
            store.add_policy_event(pid, "swap_back", 41, EVENT)
        mon.refresh()
        assert "**P3**: swap back at online episode 41" in mon._guard_note.content
    finally:
        mon.stop()
