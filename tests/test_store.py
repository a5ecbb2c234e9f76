"""Episode store: exact round trips, atomic episodes, aborted episodes, SQLite WAL, calibrations,
schema versioning and bad input. Every test runs on SQLite and (when reachable) PostgreSQL."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import sqlalchemy as sa

from interface.dataset import Episode, TrajectoryDataset
from studies.store import SCHEMA_VERSION, EpisodeStore, SchemaVersionError, StoreError

STATE_DIM, COMMAND_DIM = 2, 128


def make_episode(rng: np.random.Generator, length: int, domain: str = "nav", **meta) -> Episode:
    """A random episode whose arrays include awkward float32 values (-0.0, subnormals, extremes)."""
    s = rng.normal(size=(length + 1, STATE_DIM)).astype(np.float32)
    commands = np.maximum(rng.normal(size=(length, COMMAND_DIM)), 0).astype(np.float32)
    special = np.array(
        [
            -0.0,
            1e-45,
            np.finfo(np.float32).max,
            np.finfo(np.float32).tiny,
            -np.finfo(np.float32).eps,
        ],
        np.float32,
    )
    commands.flat[: min(commands.size, len(special))] = special[: commands.size]
    s.flat[0] = -0.0
    success = bool(rng.random() < 0.7)
    rewards = np.zeros(length, np.float32)
    if success:
        rewards[-1] = 1.0
    return Episode(
        domain=domain,
        goal=int(rng.integers(4)),
        states=s[:-1],
        next_states=s[1:],
        commands=commands,
        actions=rng.integers(0, 4, length),
        rewards=rewards,
        success=success,
        meta=dict(meta),
    )


def bits(a: np.ndarray) -> np.ndarray:
    """Raw bit pattern, so -0.0 != 0.0 and the comparison is exact."""
    return np.ascontiguousarray(a).view(np.uint32 if a.dtype == np.float32 else np.uint8)


def assert_datasets_identical(got: TrajectoryDataset, want: TrajectoryDataset) -> None:
    assert got.domain == want.domain
    for name in ("states", "next_states", "commands", "rewards"):
        g, w = getattr(got, name), getattr(want, name)
        assert g.dtype == np.float32 and g.shape == w.shape, name
        assert np.array_equal(bits(g), bits(w)), name
    for name in ("actions", "lengths", "goals"):
        g, w = getattr(got, name), getattr(want, name)
        assert g.dtype == np.int64 and np.array_equal(g, w), name
    assert got.success.dtype == bool and np.array_equal(got.success, want.success)


@pytest.fixture
def session_id(store: EpisodeStore) -> int:
    pid = store.add_participant("simulated", "sim-test")
    return store.start_session(pid, "offline", "directional")


def test_round_trip_is_bitwise_exact(store, session_id):
    rng = np.random.default_rng(0)
    episodes = [
        make_episode(
            rng, int(n), seed=i, interface_kind="directional", interface_version="v1", note=f"ep{i}"
        )
        for i, n in enumerate(rng.integers(1, 60, size=25))
    ]
    ids = [store.add_episode(e, session_id) for e in episodes]
    got = store.load_dataset("nav")
    assert_datasets_identical(got, TrajectoryDataset.from_episodes(episodes))
    # padding stays zero
    assert not got.states[~got.mask].any() and not got.commands[~got.mask].any()
    m = got.meta[3]
    assert m["episode_id"] == ids[3] and m["session_id"] == session_id
    assert m["interface_kind"] == "directional" and m["interface_version"] == "v1"
    assert m["seed"] == 3 and m["note"] == "ep3" and m["status"] == "complete"
    assert m["participant_id"] == store.get_session(session_id)["participant_id"]

    one = store.get_episode(ids[7])
    assert np.array_equal(bits(one.commands), bits(episodes[7].commands))
    assert np.array_equal(one.actions, episodes[7].actions) and one.goal == episodes[7].goal
    streamed = list(store.iter_episodes("nav", chunk_size=4))
    assert [e.meta["episode_id"] for e in streamed] == ids
    assert_datasets_identical(
        TrajectoryDataset.from_episodes(streamed), TrajectoryDataset.from_episodes(episodes)
    )


def test_filters_and_limit(store):
    rng = np.random.default_rng(1)
    p1, p2 = store.add_participant("simulated"), store.add_participant("recorded", "x2t-P3")
    s1 = store.start_session(p1, "offline", "directional")
    s2 = store.start_session(p2, "A", "orbit")
    e1 = [store.add_episode(make_episode(rng, 5), s1) for _ in range(3)]
    e2 = [store.add_episode(make_episode(rng, 7), s2) for _ in range(2)]
    store.add_episode(make_episode(rng, 4, domain="pushing"), s1)
    assert [m["episode_id"] for m in store.load_dataset("nav").meta] == e1 + e2
    assert [m["episode_id"] for m in store.load_dataset("nav", session_ids=[s2]).meta] == e2
    assert [m["episode_id"] for m in store.load_dataset("nav", participant_ids=[p1]).meta] == e1
    assert [m["episode_id"] for m in store.load_dataset("nav", phases=["A"]).meta] == e2
    assert store.load_dataset("nav", limit=2).n_episodes == 2
    assert store.load_dataset("nav", session_ids=[s2]).meta[0]["interface_kind"] == "orbit"
    assert store.load_dataset("pushing").n_episodes == 1
    with pytest.raises(StoreError, match="no complete episodes of domain 'lander'"):
        store.load_dataset("lander")


def test_failed_insert_leaves_no_partial_episode(store, session_id):
    rng = np.random.default_rng(2)
    kept = store.add_episode(make_episode(rng, 10), session_id)
    before = store.counts()

    def fail_on_steps(conn, cursor, statement, parameters, context, executemany):
        if statement.lstrip().upper().startswith("INSERT INTO STEPS"):
            raise RuntimeError("disk unplugged mid-episode")

    # The episode row is inserted first, in the same transaction; the step insert then fails.
    sa.event.listen(store.engine, "before_cursor_execute", fail_on_steps)
    try:
        with pytest.raises(RuntimeError, match="disk unplugged"):
            store.add_episode(make_episode(rng, 50), session_id)
    finally:
        sa.event.remove(store.engine, "before_cursor_execute", fail_on_steps)
    assert store.counts() == before
    assert store.episode_ids() == [kept]
    # the store is still usable and ids carry on
    again = store.add_episode(make_episode(rng, 3), session_id)
    assert store.load_dataset("nav").lengths.tolist() == [10, 3]
    assert again > kept


def test_driver_failure_halfway_through_the_steps_rolls_back(tmp_path):
    """SQLite executemany that dies at row 25 of 50, after rows 0..24 were inserted."""
    store = EpisodeStore(tmp_path / "half.db")
    sid = store.start_session(store.add_participant("simulated"), "offline", "directional")

    def break_row_25(conn, cursor, statement, parameters, context, executemany):
        if executemany and statement.upper().startswith("INSERT INTO STEPS"):
            parameters = list(parameters)
            parameters[25] = parameters[25][:-1]  # wrong number of bindings for this row only
        return statement, parameters

    sa.event.listen(store.engine, "before_cursor_execute", break_row_25, retval=True)
    with pytest.raises(sa.exc.DBAPIError):
        store.add_episode(make_episode(np.random.default_rng(3), 50), sid)
    sa.event.remove(store.engine, "before_cursor_execute", break_row_25)
    assert store.counts()["episodes"] == 0 and store.counts()["steps"] == 0
    store.close()


def test_aborted_episodes_are_kept_but_not_loaded_by_default(store, session_id):
    rng = np.random.default_rng(4)
    done = make_episode(rng, 8)
    complete_id = store.add_episode(done, session_id)

    # the live path: open, append step by step, then the participant closes the tab
    live = make_episode(rng, 5)
    eid = store.open_episode(
        session_id, "nav", live.goal, STATE_DIM, COMMAND_DIM, interface_version="v2", seed=11
    )
    for t in range(3):
        store.append_step(
            eid,
            t,
            live.states[t],
            live.next_states[t],
            live.commands[t],
            int(live.actions[t]),
            float(live.rewards[t]),
        )
    store.append_steps(
        eid,
        3,
        live.states[3:],
        live.next_states[3:],
        live.commands[3:],
        live.actions[3:],
        live.rewards[3:],
    )
    in_progress = store.get_episode(eid)
    assert in_progress.meta["status"] == "open" and in_progress.length == 5
    assert store.load_dataset("nav", status="open").lengths.tolist() == [5]
    assert store.abort_episode(eid, reason="participant closed the tab") == 5

    default = store.load_dataset("nav")
    assert [m["episode_id"] for m in default.meta] == [complete_id]
    aborted = store.load_dataset("nav", status="aborted")
    assert aborted.meta[0]["episode_id"] == eid and aborted.meta[0]["status"] == "aborted"
    assert aborted.meta[0]["abort_reason"] == "participant closed the tab"
    assert aborted.lengths.tolist() == [5] and not aborted.success[0]
    assert np.array_equal(bits(aborted.commands[0]), bits(live.commands))
    assert np.array_equal(aborted.actions[0], live.actions)
    assert store.load_dataset("nav", status=None).n_episodes == 2

    # a closed episode takes no more steps and cannot be closed again
    with pytest.raises(StoreError, match="aborted, not open"):
        store.append_step(eid, 5, live.states[0], live.next_states[0], live.commands[0], 0, 0.0)
    with pytest.raises(StoreError, match="not open"):
        store.finish_episode(eid, success=True)

    # whole aborted episodes (e.g. imported) and leftovers from a crashed server
    store.add_episode(make_episode(rng, 2), session_id, status="aborted")
    left_open = store.open_episode(session_id, "nav", 1, STATE_DIM, COMMAND_DIM)
    assert store.load_dataset("nav").n_episodes == 1
    assert store.abort_open_episodes() == [left_open]
    assert store.get_episode(left_open).meta["status"] == "aborted"
    assert store.get_episode(left_open).length == 0
    assert store.load_dataset("nav", status="aborted").n_episodes == 3


def test_live_episode_finishes_complete_and_rejects_gaps(store, session_id):
    rng = np.random.default_rng(5)
    ep = make_episode(rng, 4)
    eid = store.open_episode(session_id, "nav", ep.goal, STATE_DIM, COMMAND_DIM)
    store.append_steps(eid, 0, ep.states, ep.next_states, ep.commands, ep.actions, ep.rewards)
    with pytest.raises(StoreError, match="overlap"):
        store.append_step(eid, 2, ep.states[2], ep.next_states[2], ep.commands[2], 1, 0.0)
    assert store.finish_episode(eid, success=ep.success) == 4
    got = store.load_dataset("nav")
    assert_datasets_identical(got, TrajectoryDataset.from_episodes([ep]))

    gap = store.open_episode(session_id, "nav", 0, STATE_DIM, COMMAND_DIM)
    store.append_step(gap, 0, ep.states[0], ep.next_states[0], ep.commands[0], 0, 0.0)
    store.append_step(gap, 2, ep.states[2], ep.next_states[2], ep.commands[2], 0, 0.0)
    with pytest.raises(StoreError, match="steps are missing"):
        store.finish_episode(gap, success=False)
    with pytest.raises(StoreError, match="shape"):
        store.append_step(gap, 3, np.zeros(3), ep.next_states[0], ep.commands[0], 0, 0.0)


def test_calibration_samples_round_trip(store, session_id):
    rng = np.random.default_rng(6)
    feats = rng.random((40, COMMAND_DIM), dtype=np.float32)
    feats[0, 0] = -0.0
    labels = np.repeat(np.arange(4), 10)
    xy = np.stack([np.cos(labels * np.pi / 2), np.sin(labels * np.pi / 2)], axis=1) * 300.0
    params = {"kind": "ridge", "alpha": 1.0, "weights": rng.normal(size=(2, 129)).tolist()}
    cid = store.add_calibration(session_id, "directional", params, feats, xy, labels)
    store.add_calibration(
        session_id, "directional", {"kind": "labels-only"}, feats[:4], target_labels=labels[:4]
    )

    rec = store.get_calibration(cid)
    assert rec.session_id == session_id and rec.interface_kind == "directional"
    assert rec.params == params
    assert rec.features.dtype == np.float32 and np.array_equal(bits(rec.features), bits(feats))
    assert np.array_equal(rec.targets_xy, xy) and np.array_equal(rec.target_labels, labels)
    both = store.calibrations(session_id)
    assert [c.id for c in both] == [cid, cid + 1] and both[1].targets_xy is None
    assert store.counts()["calibration_samples"] == 44
    with pytest.raises(StoreError, match="targets_xy has shape"):
        store.add_calibration(session_id, "directional", {}, feats, xy[:5])
    with pytest.raises(StoreError, match="no session with id 999"):
        store.add_calibration(999, "directional", {}, feats, xy)
    assert store.counts()["calibrations"] == 2


def test_bad_input_is_refused_and_writes_nothing(store, session_id):
    rng = np.random.default_rng(7)
    ep = make_episode(rng, 6)
    before = store.counts()
    with pytest.raises(StoreError, match="no session with id 12345"):
        store.add_episode(ep, 12345)
    with pytest.raises(StoreError, match="JSON-serialisable"):
        store.add_episode(make_episode(rng, 3, callback=object()), session_id)
    with pytest.raises(StoreError, match="JSON-serialisable"):
        store.add_episode(make_episode(rng, 3, score=float("nan")), session_id)
    bad = make_episode(rng, 6)
    bad.actions = bad.actions + 0.5  # not integers
    with pytest.raises(StoreError, match="actions must hold integers"):
        store.add_episode(bad, session_id)
    with pytest.raises(StoreError, match="status"):
        store.add_episode(ep, session_id, status="open")
    with pytest.raises(StoreError, match="participant kind"):
        store.add_participant("robot")
    with pytest.raises(StoreError, match="unknown episode status"):
        store.load_dataset("nav", status="finished")
    assert store.counts() == before
    # numpy scalars in meta are fine
    eid = store.add_episode(make_episode(rng, 2, sigma=np.float32(0.5), k=np.int64(3)), session_id)
    assert store.get_episode(eid).meta["k"] == 3


def test_survey_responses(store, session_id):
    store.add_survey_response(session_id, "likert_control", 6)
    store.add_survey_response(session_id, "comments", text="the agent drifted left")
    got = store.survey_responses(session_id)
    assert [(r["item"], r["value"], r["text"]) for r in got] == [
        ("likert_control", 6.0, None),
        ("comments", None, "the agent drifted left"),
    ]
    with pytest.raises(StoreError, match="give a value or a text"):
        store.add_survey_response(session_id, "empty")


def test_schema_version_row_and_newer_schema_refused(store_url):
    store = EpisodeStore(store_url)
    assert store.schema_version == SCHEMA_VERSION
    with store.engine.begin() as conn:
        conn.execute(
            sa.text("update store_info set value = :v where key = 'schema_version'"),
            {"v": str(SCHEMA_VERSION + 1)},
        )
    store.close()
    with pytest.raises(SchemaVersionError, match=f"version {SCHEMA_VERSION + 1}, newer"):
        EpisodeStore(store_url)
    # refusing changed nothing
    engine = sa.create_engine(store_url)
    with engine.connect() as conn:
        v = conn.execute(sa.text("select value from store_info where key='schema_version'"))
        assert v.scalar_one() == str(SCHEMA_VERSION + 1)
    engine.dispose()


def test_foreign_or_corrupt_database_is_refused(tmp_path):
    foreign = tmp_path / "foreign.db"
    engine = sa.create_engine(f"sqlite:///{foreign}")
    with engine.begin() as conn:
        conn.execute(sa.text("create table episodes (x integer)"))
    engine.dispose()
    with pytest.raises(StoreError, match="not an ORBIT episode store"):
        EpisodeStore(foreign)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not a database" * 100)
    with pytest.raises(StoreError, match="cannot open store"):
        EpisodeStore(junk)
    assert junk.read_bytes() == b"this is not a database" * 100
    with pytest.raises(StoreError, match="is a directory"):
        EpisodeStore(tmp_path)


def test_sqlite_wal_and_foreign_keys(tmp_path):
    path = tmp_path / "wal.db"
    store = EpisodeStore(path)  # a bare path means SQLite
    assert store.url.startswith("sqlite:///")
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
    sid = store.start_session(store.add_participant("human"), "A", "orbit")
    store.add_episode(make_episode(np.random.default_rng(8), 4), sid)
    assert (tmp_path / "wal.db-wal").exists()

    # foreign keys are enforced by the database itself, not only by the store's checks
    with pytest.raises(sa.exc.IntegrityError):
        with store.engine.begin() as conn:
            conn.execute(
                sa.text(
                    "insert into steps (episode_id, t, state, next_state, command, "
                    "action, reward) values (999, 0, x'00', x'00', x'00', 0, 0)"
                )
            )

    # WAL: a writer commits while a reader holds an open snapshot (a rollback journal would
    # block the commit until the reader finished), and the reader keeps its snapshot.
    reader = store.engine.connect()
    tx = reader.begin()
    count = sa.text("select count(*) from episodes")
    assert reader.execute(count).scalar_one() == 1
    other = EpisodeStore(path, busy_timeout_s=0.5)
    other.add_episode(make_episode(np.random.default_rng(9), 3), sid)
    assert reader.execute(count).scalar_one() == 1
    tx.commit()
    assert reader.execute(count).scalar_one() == 2
    reader.close()
    other.close()
    store.close()
    assert not (tmp_path / "wal.db-wal").exists() or (tmp_path / "wal.db-wal").stat().st_size == 0


def test_concurrent_writers_queue_instead_of_failing(store_url):
    """Two stores (as two processes would) writing episodes at the same time."""
    rng = np.random.default_rng(9)
    stores = [EpisodeStore(store_url), EpisodeStore(store_url)]
    sid = stores[0].start_session(stores[0].add_participant("simulated"), "offline", "directional")
    episodes = [[make_episode(rng, 20) for _ in range(15)] for _ in stores]
    errors: list[BaseException] = []

    def write(st: EpisodeStore, eps: list[Episode]) -> None:
        try:
            for e in eps:
                st.add_episode(e, sid)
        except BaseException as e:  # report in the main thread
            errors.append(e)

    threads = [
        threading.Thread(target=write, args=(s, e)) for s, e in zip(stores, episodes, strict=True)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    ds = stores[1].load_dataset("nav")
    assert ds.n_episodes == 30 and ds.n_steps == 600
    for s in stores:
        s.close()


def test_postgres_urls_select_psycopg3():
    from studies.store import normalize_url

    assert normalize_url("postgresql://u@h:5/db") == "postgresql+psycopg://u@h:5/db"
    assert normalize_url("postgres://u@h/db") == "postgresql+psycopg://u@h/db"
    assert normalize_url("sqlite:///x.db") == "sqlite:///x.db"


def test_simultaneous_first_open_creates_the_schema_once(store_url):
    stores: list[EpisodeStore] = []
    errors: list[BaseException] = []

    def open_store() -> None:
        try:
            stores.append(EpisodeStore(store_url))
        except BaseException as e:  # report in the main thread
            errors.append(e)

    threads = [threading.Thread(target=open_store) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert stores[0].counts()["store_info"] == 3
    for s in stores:
        s.close()
