"""Issue 15 item 8: participant links are found by an indexed hash, and can be revoked and
re-issued (API); a revoked link opens nothing and closes a connected page. The real app
(TestClient, its WebSocket), a real SQLite file."""

from __future__ import annotations

import sqlalchemy as sa
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.app import create_app
from server.settings import Settings
from studies.store import EpisodeStore

TOKEN = "links-hardening-" + "l" * 20
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PROTOCOL = {
    "name": "links",
    "calibrate_at_start": False,
    "phases": [{"id": "A", "interface": "orbit", "episodes": 1, "calibrate": "never"}],
}


def _client(tmp_path) -> TestClient:
    s = Settings(db_url=f"sqlite:///{tmp_path / 'l.db'}", token=TOKEN, runs_dir=tmp_path / "r")
    return TestClient(create_app(s))


def _ws_first(client: TestClient, secret: str) -> dict:
    with client.websocket_connect(f"/ws/participant/{secret}") as ws:
        return ws.receive_json()


def test_revoke_and_reissue_a_link(tmp_path):
    with _client(tmp_path) as client:
        sid = client.post(
            "/api/studies", json={"name": "s", "protocol": PROTOCOL}, headers=AUTH
        ).json()["id"]
        p = client.post(f"/api/studies/{sid}/participants", json={"code": "P1"}, headers=AUTH)
        p = p.json()
        other = client.post(f"/api/studies/{sid}/participants", json={"code": "P2"}, headers=AUTH)
        other = other.json()
        base = f"/api/studies/{sid}/participants/{p['participant_id']}"
        assert client.get(f"/api/participant/{p['secret']}").status_code == 200
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            assert ws.receive_json()["type"] == "welcome"
            r = client.post(f"{base}/revoke", headers=AUTH)
            assert r.status_code == 200 and r.json()["revoked"] == 1
            try:  # the open page is closed with 4403
                while True:
                    ws.receive_json()
            except WebSocketDisconnect as e:
                assert e.code == 4403
        assert client.get(f"/api/participant/{p['secret']}").status_code == 404
        assert _ws_first(client, p["secret"])["code"] == "unknown_link"
        # a new link: works, keeps the participant; the old one stays dead
        n = client.post(f"{base}/link", headers=AUTH)
        assert n.status_code == 201 and n.json()["secret"] != p["secret"]
        info = client.get(f"/api/participant/{n.json()['secret']}").json()
        assert info["code"] == "P1"
        assert client.get(f"/api/participant/{p['secret']}").status_code == 404
        assert _ws_first(client, n.json()["secret"])["type"] == "welcome"
        # the neighbour's link is untouched; unknown ids are 404
        assert client.get(f"/api/participant/{other['secret']}").json()["code"] == "P2"
        assert (
            client.post(f"/api/studies/{sid}/participants/9999/revoke", headers=AUTH).status_code
            == 404
        )
        assert client.post(f"{base}/revoke").status_code == 401  # and it needs the token


def test_link_lookup_is_an_indexed_hash_and_old_links_keep_working(tmp_path):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    # A participant registered the old way: hash only in meta, no links row.
    import hashlib

    from server.live.records import StudyRecords
    from studies.protocol import parse_protocol

    with EpisodeStore(url) as store:
        sid = store.add_study("old", parse_protocol(PROTOCOL).model_dump(mode="json"))
        secret = "old-style-secret-" + "x" * 20
        store.add_participant(
            "human",
            "OLD",
            {
                "study_id": sid,
                "index": 0,
                "order": ["A"],
                "link_sha256": hashlib.sha256(secret.encode()).hexdigest(),
            },
        )
        rec = StudyRecords(store)
        assert rec.participant_by_secret(secret).code == "OLD"
        insp = sa.inspect(store.engine)
        assert insp.get_pk_constraint("participant_links")["constrained_columns"] == [
            "secret_sha256"
        ]
        # the lookup reads one row by primary key (SQLite's plan says so)
        with store.engine.connect() as conn:
            plan = conn.exec_driver_sql(
                "explain query plan select participant_id from participant_links "
                "where secret_sha256 = 'x' and revoked_at is null"
            ).all()
        assert any("USING INDEX" in str(row) or "PRIMARY KEY" in str(row) for row in plan), plan
    with _client(tmp_path) as client:
        assert client.get(f"/api/participant/{secret}").json()["code"] == "OLD"
