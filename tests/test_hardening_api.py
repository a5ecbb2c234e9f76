"""Issue 15 items 6, 12 and 14: what a posted protocol and a survey can do. The real app
(FastAPI TestClient over the participant WebSocket), a real SQLite file."""

from __future__ import annotations

import itertools
import json
import sqlite3

import numpy as np
import pytest
from fastapi.testclient import TestClient

from interface.dataset import Episode
from server.app import create_app
from server.live.records import StudyRecords
from server.settings import Settings
from studies.protocol import MAX_PHASES, ProtocolError, parse_protocol
from studies.store import EpisodeStore

TOKEN = "api-hardening-" + "a" * 20
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _client(tmp_path) -> TestClient:
    s = Settings(
        db_url=f"sqlite:///{tmp_path / 'api.db'}",
        token=TOKEN,
        runs_dir=tmp_path / "runs",
        finetune_process=False,
    )
    return TestClient(create_app(s))


def _phases(n: int) -> list[dict]:
    return [
        {"id": f"P{i}", "interface": "orbit", "episodes": 1, "calibrate": "never"} for i in range(n)
    ]


def test_protocol_names_only_never_paths(tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    doc = {"name": "evil", "phases": _phases(1)}
    (outside / "evil.json").write_text(json.dumps(doc))
    with _client(tmp_path) as client:
        for given in (str(outside / "evil.json"), "../elsewhere/evil.json", "evil.toml", "Evil"):
            r = client.post("/api/studies", json={"name": "s", "protocol": given}, headers=AUTH)
            assert r.status_code == 422, (given, r.status_code)
            assert "not a name" in r.text
        # a shipped protocol by name, and a whole posted document, still work
        r = client.post("/api/studies", json={"name": "s1", "protocol": "user_study"}, headers=AUTH)
        assert r.status_code == 201, r.text
        r = client.post("/api/studies", json={"name": "s2", "protocol": doc}, headers=AUTH)
        assert r.status_code == 201, r.text


def test_phase_count_and_total_episodes_are_capped(tmp_path):
    with pytest.raises(ProtocolError, match=f"at most {MAX_PHASES}"):
        parse_protocol({"name": "many", "counterbalance": True, "phases": _phases(12)})
    huge = [{"id": "A", "interface": "orbit", "episodes": 100_000, "sessions": 1000}]
    with pytest.raises(ProtocolError, match="more than 100000"):
        parse_protocol({"name": "huge", "phases": huge})
    with _client(tmp_path) as client:  # and over the API: 422, the server goes on
        body = {
            "name": "s",
            "protocol": {"name": "many", "counterbalance": True, "phases": _phases(12)},
        }
        assert client.post("/api/studies", json=body, headers=AUTH).status_code == 422
        assert client.get("/api/health").status_code == 200


def test_order_for_is_the_ith_permutation_computed_directly():
    p = parse_protocol({"name": "four", "counterbalance": True, "phases": _phases(4)})
    perms = list(itertools.permutations([ph.id for ph in p.phases]))
    assert [p.order_for(i) for i in range(60)] == [perms[i % 24] for i in range(60)]
    p8 = parse_protocol({"name": "eight", "counterbalance": True, "phases": _phases(8)})
    assert p8.order_for(40_319) == tuple(f"P{i}" for i in reversed(range(8)))
    assert p8.order_for(40_320) == tuple(f"P{i}" for i in range(8))


SURVEY_PROTOCOL = {
    "name": "survey_only",
    "calibrate_at_start": False,
    "survey": {"likert": ["q1", "q2", "q3"], "free_text": ["strategy"]},
    "phases": [{"id": "A", "interface": "orbit", "episodes": 1, "calibrate": "never"}],
}


def _at_survey(tmp_path, client: TestClient) -> str:
    """A participant whose one episode is stored (as the live server stores it): the
    survey is due."""
    r = client.post("/api/studies", json={"name": "sv", "protocol": SURVEY_PROTOCOL}, headers=AUTH)
    sid = r.json()["id"]
    p = client.post(f"/api/studies/{sid}/participants", json={"code": "P01"}, headers=AUTH)
    secret = p.json()["secret"]
    with EpisodeStore(f"sqlite:///{tmp_path / 'api.db'}") as store:
        rec = StudyRecords(store)
        ref = rec.participants(sid)[0]
        proto = rec.study_protocol(sid)
        session = rec.ensure_block_session(ref, proto.plan(ref.order)[0])
        ep = Episode(
            "nav", 0, np.zeros((2, 4), np.float32), np.zeros((2, 4), np.float32),
            np.zeros((2, 128), np.float32), np.zeros(2, np.int64), np.array([0, 1], np.float32),
            True,
        )  # fmt: skip
        store.add_episode(ep, session)
    return secret


def _survey_rows(tmp_path) -> int:
    con = sqlite3.connect(tmp_path / "api.db")
    try:
        return con.execute("select count(*) from survey_responses").fetchone()[0]
    finally:
        con.close()


def _recv_until(ws, kinds: set[str]) -> dict:
    while True:
        m = ws.receive_json()
        if m["type"] in kinds:
            return m


def test_survey_answers_are_one_transaction(tmp_path):
    """The database refuses the free-text answer (a real SQLite trigger): none of the
    survey may be stored, and the survey stays due. Old code wrote the Likert answers one
    transaction each, so the survey counted as done with its text missing."""
    with _client(tmp_path) as client:
        secret = _at_survey(tmp_path, client)
        con = sqlite3.connect(tmp_path / "api.db")
        con.execute(
            "create trigger no_text before insert on survey_responses when new.text is not null "
            "begin select raise(abort, 'text refused'); end"
        )
        con.commit()
        with client.websocket_connect(f"/ws/participant/{secret}") as ws:
            prog = _recv_until(ws, {"progress"})
            assert prog["stage"] == "survey"
            answer = {"type": "survey", "phase": "A", "likert": [4, 5, 6], "text": ["look"]}
            ws.send_json(answer)
            err = _recv_until(ws, {"error", "survey_saved"})
            assert err["type"] == "error" and err["code"] == "store_error"
            assert _survey_rows(tmp_path) == 0
            con.execute("drop trigger no_text")
            con.commit()
            con.close()
            ws.send_json({"type": "hello"})
            assert _recv_until(ws, {"progress"})["stage"] == "survey"  # still due
            ws.send_json(answer)
            assert _recv_until(ws, {"error", "survey_saved"})["type"] == "survey_saved"
            assert _survey_rows(tmp_path) == 4
