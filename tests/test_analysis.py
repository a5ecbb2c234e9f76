"""Study analysis: the numbers behind Fig. 4a-c / Fig. 5 / Table III, and a tiny simulated study
run end to end through a real SQLite store (recorded-gaze users, ORBIT pretrained + fine-tuned)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from interface.dataset import Episode
from studies.analysis import (
    DIRECTIONAL,
    FIGURES,
    ORBIT,
    AnalysisConfig,
    ParticipantData,
    StudyData,
    command_distance,
    mean_and_band,
    survey_table,
    trailing_success_rate,
    visited_positions,
)

# ---------------------------------------------------------------------------- the numbers


def test_trailing_success_rate_is_a_trailing_window_mean():
    r = trailing_success_rate(np.array([1, 0, 1, 1, 0], float), window=2)
    np.testing.assert_allclose(r, [1.0, 0.5, 0.5, 1.0, 0.5])
    np.testing.assert_allclose(
        trailing_success_rate(np.array([0, 1, 1], float), window=10), [0.0, 0.5, 2 / 3]
    )
    with pytest.raises(ValueError):
        trailing_success_rate(np.ones(3), window=0)


def test_mean_and_band_is_a_student_t_interval_per_episode():
    curves = [np.array([0.0, 0.5, 1.0]), np.array([1.0, 0.5]), np.array([0.5, 1.0, 0.0])]
    mean, lo, hi, n = mean_and_band(curves, confidence=0.9)
    np.testing.assert_array_equal(n, [3, 3, 2])
    for t in range(3):
        vals = np.array([c[t] for c in curves if len(c) > t])
        np.testing.assert_allclose(mean[t], vals.mean())
        a, b = stats.t.interval(0.9, len(vals) - 1, loc=vals.mean(), scale=stats.sem(vals))
        np.testing.assert_allclose([lo[t], hi[t]], [a, b])
    mean1, lo1, hi1, _ = mean_and_band([np.array([0.2, 0.4])], 0.95)  # one participant: no band
    np.testing.assert_allclose(lo1, mean1)
    np.testing.assert_allclose(hi1, mean1)


def test_command_distance_is_l2_between_mean_features():
    a = np.array([[0.0, 0.0], [2.0, 0.0]])  # mean (1, 0)
    b = np.array([[1.0, 3.0], [1.0, 1.0]])  # mean (1, 2)
    assert command_distance(a, b) == pytest.approx(2.0)
    assert np.isnan(command_distance(None, b))


def test_visited_positions_drops_repeated_states_from_real_navigation_steps():
    from interface.domains.navigation import ARENA_HALF, BatchNavigation

    dom = BatchNavigation(1, step_length=0.025)
    dom.reset(np.random.default_rng(0), np.array([0]))
    dom.positions[:] = [[ARENA_HALF - 0.05, 0.3]]  # two steps from the right border, then blocked
    states, nexts = [], []
    for _ in range(5):
        s = dom.states()[0].copy()
        nxt, _, _ = dom.step(np.array([0]))  # 0 = right
        states.append(s)
        nexts.append(nxt[0].copy())
    ep = Episode(
        domain="nav",
        goal=0,
        states=np.array(states),
        next_states=np.array(nexts),
        commands=np.zeros((5, 128), np.float32),
        actions=np.zeros(5, np.int64),
        rewards=np.zeros(5, np.float32),
        success=False,
    )
    pos = visited_positions([ep])
    # s_0 = 0.55, 0.575, 0.6, then stuck at 0.6 for 3 more steps: 3 distinct consecutive states.
    np.testing.assert_allclose(pos[:, 0], ARENA_HALF + np.array([-0.05, -0.025, 0.0]), atol=1e-6)
    assert len(pos) == 3


def _survey_study(answers: dict[int, tuple[float, float]]) -> StudyData:
    people = [
        ParticipantData(
            participant_id=i, label=f"P{i}", survey={DIRECTIONAL: {"q": d}, ORBIT: {"q": o}}
        )
        for i, (d, o) in answers.items()
    ]
    return StudyData(name="s", domain="nav", participants=people, items=("q",))


def test_survey_rm_anova_with_two_levels_matches_the_paired_t_test():
    rng = np.random.default_rng(3)
    d, o = rng.integers(1, 8, 6).astype(float), rng.integers(1, 8, 6).astype(float)
    row = survey_table(_survey_study({i: (d[i], o[i]) for i in range(6)}))[0]
    t, p = stats.ttest_rel(o, d)
    assert row.n == 6
    assert row.p == pytest.approx(p, rel=1e-9)
    assert row.f == pytest.approx(t**2, rel=1e-9)
    assert row.means == {DIRECTIONAL: pytest.approx(d.mean()), ORBIT: pytest.approx(o.mean())}


def test_survey_without_within_subject_variance_reports_no_p_value():
    row = survey_table(_survey_study({0: (3, 5), 1: (4, 6), 2: (1, 3)}))[0]  # every difference = 2
    assert np.isnan(row.p) and row.n == 3


# ---------------------------------------------------------------------------- a simulated study

TINY = dict(
    participants=2,
    episodes_a=5,
    episodes_b=2,
    offline_sessions=2,
    offline_episodes=10,
    orbit_scale="tiny",
    seed=5,
    orbit_overrides=dict(
        encoder_steps=20,
        value_steps=30,
        policy_steps=30,
        finetune_n=2,
        finetune_m=2,
        finetune_pool=8,
    ),
)


def _simulate(url: str, **changes) -> dict:
    from studies.simulate import SimulationConfig, simulate_study

    return simulate_study(url, SimulationConfig(**{**TINY, **changes}), log=lambda _m: None)


@pytest.fixture(scope="module")
def sim_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "sim.db"
    summary = _simulate(f"sqlite:///{path}")
    return path, summary


def _sessions(path):
    from studies.store import EpisodeStore
    from studies.store.listing import find_study, list_participants, list_sessions

    store = EpisodeStore(path)
    study = find_study(store, "simulated_user_study")
    sessions = list_sessions(store, study["id"])
    people = {p["id"]: p for p in list_participants(store)}
    return store, study, sessions, people


def test_simulated_study_follows_the_counterbalanced_protocol(sim_db):
    path, summary = sim_db
    store, study, sessions, people = _sessions(path)
    try:
        assert study["protocol"]["simulated"] is True
        by_pid: dict[int, list[dict]] = {}
        for s in sessions:
            by_pid.setdefault(s["participant_id"], []).append(s)
        assert len(by_pid) == 3  # 2 participants + the offline user
        orders = []
        for ss in by_pid.values():
            orders.append("".join(s["phase"] for s in ss))
            for s in ss:
                n = len(store.episode_ids(session_ids=[s["id"]], status="complete"))
                assert (
                    n
                    == {"directional": TINY["episodes_a"], "orbit": TINY["episodes_b"]}[
                        s["interface_kind"]
                    ]
                )
                survey = store.survey_responses(s["id"])
                assert len(survey) == 9  # 8 Likert items + the free-text question
                assert all(r["text"].startswith("[simulated]") for r in survey)
                assert all(1 <= r["value"] <= 7 for r in survey if r["value"] is not None)
            # One calibration at the start of the study, in the first block's session.
            assert [len(store.calibrations(s["id"])) for s in ss] == [1, 0]
            assert store.calibrations(ss[0]["id"])[0].features.shape == (80, 128)  # 4 x 20
        assert orders == ["AB", "BA", "AB"]
        assert {people[p]["label"] for p in by_pid} == {"x2t-P5", "x2t-P4", "x2t-P0"}
    finally:
        store.close()


def test_simulated_study_is_deterministic(tmp_path):
    from studies.store import EpisodeStore

    small = dict(
        participants=1,
        include_offline_user=False,
        episodes_a=3,
        episodes_b=1,
        offline_sessions=1,
        offline_episodes=5,
    )
    for name in ("a", "b"):
        _simulate(f"sqlite:///{tmp_path / name}.db", **small)
    with EpisodeStore(tmp_path / "a.db") as a, EpisodeStore(tmp_path / "b.db") as b:
        da, db = a.load_dataset("nav"), b.load_dataset("nav")
        assert da.n_episodes == db.n_episodes == 5 + 3 + 1
        np.testing.assert_array_equal(da.actions, db.actions)
        np.testing.assert_array_equal(da.commands, db.commands)
        np.testing.assert_array_equal(da.states, db.states)
        sa = [r["value"] for sid in (2, 3) for r in a.survey_responses(sid)]
        sb = [r["value"] for sid in (2, 3) for r in b.survey_responses(sid)]
        assert sa == sb and len(sa) == 18


def test_analysis_of_the_simulated_study_matches_the_store(sim_db, tmp_path):
    from studies.analysis import analyze

    path, _ = sim_db
    res = analyze(
        f"sqlite:///{path}", tmp_path / "report", cfg=AnalysisConfig(window=3, orbit_last=2)
    )
    store, study, sessions, people = _sessions(path)
    try:
        from studies.store.listing import find_study, list_sessions

        off_study = find_study(store, "simulated_user_study_offline")
        ref = np.concatenate(
            [
                c.features
                for s in list_sessions(store, off_study["id"])
                for c in store.calibrations(s["id"])
            ]
        )
        assert len(ref) == TINY["offline_sessions"] * 80
        rows = {r["label"]: r for r in res["participants"]}
        assert set(rows) == {"x2t-P5", "x2t-P4", "x2t-P0"}
        assert [r["is_offline_user"] for r in res["participants"] if r["label"] == "x2t-P0"] == [
            True
        ]
        for r in rows.values():
            pid = r["participant_id"]
            # Independently through the store's filtered loader (phase labels), not the session
            # list.
            a_phase = store.load_dataset("nav", participant_ids=[pid], phases=["A"])
            b_phase = store.load_dataset("nav", participant_ids=[pid], phases=["B"])
            assert r["n_directional"] == TINY["episodes_a"] and r["n_orbit"] == TINY["episodes_b"]
            assert r["directional_success"] == pytest.approx(a_phase.success.mean())
            assert r["orbit_success"] == pytest.approx(b_phase.success[-2:].mean())
            assert r["orbit_success_all"] == pytest.approx(b_phase.success.mean())
            mine = np.concatenate(
                [
                    c.features
                    for s in sessions
                    if s["participant_id"] == pid
                    for c in store.calibrations(s["id"])
                ]
            )
            assert r["command_distance"] == pytest.approx(
                float(np.linalg.norm(mine.mean(0) - ref.mean(0))), rel=1e-5
            )
        # Fig. 4a means exclude the offline user (2 main participants).
        assert max(res["curves"][DIRECTIONAL]["n"]) == 2
        assert len(res["curves"][DIRECTIONAL]["mean"]) == TINY["episodes_a"]
        assert len(res["curves"][ORBIT]["offline_user"]) == TINY["episodes_b"]
        assert [s["n"] for s in res["survey"]] == [2] * 8
        assert (
            res["finetune_update_s"]["n"] == 3 * TINY["episodes_b"]
        )  # one update per ORBIT episode
    finally:
        store.close()
    out = tmp_path / "report"
    md = (out / "report.md").read_text()
    assert "SIMULATED STUDY" in md and "Table III" in md
    import matplotlib.image as mpimg

    for name in FIGURES.values():
        img = mpimg.imread(out / name)
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05, f"{name} looks blank"
        assert f"]({name})" in md
    assert json.loads((out / "results.json").read_text())["simulated"] is True


def test_analyze_cli_json_and_bad_input(sim_db, tmp_path):
    from server.cli import app

    path, _ = sim_db
    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "analyze",
            "--db",
            str(path),
            "--out",
            str(tmp_path / "r"),
            "--json",
            "--study",
            "simulated_user_study",
        ],
    )
    assert res.exit_code == 0, res.output
    assert len(json.loads(res.output)["participants"]) == 3
    missing = runner.invoke(
        app, ["analyze", "--db", str(tmp_path / "nope.db"), "--out", str(tmp_path / "x")]
    )
    assert missing.exit_code == 2 and "no database" in missing.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "nope.db").exists()
    unknown = runner.invoke(
        app,
        ["analyze", "--db", str(path), "--out", str(tmp_path / "y"), "--study", "no_such_study"],
    )
    assert unknown.exit_code == 2 and "no study" in unknown.output
    assert not (tmp_path / "y").exists()


def test_simulate_study_cli_rejects_bad_input_before_writing(tmp_path):
    from server.cli import app

    db = tmp_path / "s.db"
    res = CliRunner().invoke(app, ["simulate-study", "--db", str(db), "--participants", "0"])
    assert res.exit_code == 2 and "participants" in res.output
    res = CliRunner().invoke(app, ["simulate-study", "--db", str(db), "--set", "no_such_field=1"])
    assert res.exit_code == 2 and "OrbitConfig field" in res.output
    assert not db.exists()


def test_load_study_reads_a_hand_built_study_on_every_store_backend(store):
    """The loader and the listings on SQLite and PostgreSQL: which sessions belong to the study,
    phase order, calibrations, survey answers and the offline user's reference features."""
    from interface.directional import DirectionalInterface
    from interface.rollout import rollout
    from interface.users import RecordedGazeUser
    from studies.analysis import compute_results, load_study

    rng = np.random.default_rng(0)
    expert = store.add_participant("recorded", "expert")
    off = store.add_study("offline_x", {"domain": "nav"})
    sid = store.start_session(expert, "offline", "directional", study_id=off)
    ref = rng.normal(size=(8, 128)).astype(np.float32)
    store.add_calibration(sid, "directional", {}, ref, target_labels=np.arange(8) % 4)
    study = store.add_study(
        "hand_built",
        {"domain": "nav", "offline_study": "offline_x", "survey": {"likert": ["q1", "q2"]}},
    )
    other = store.add_study("unrelated", {"domain": "nav"})
    user = RecordedGazeUser("nav", 3, session="default")
    itf = DirectionalInterface.calibrate("nav", user, rng, samples_per_direction=5)
    want = {}
    for k, order in enumerate(("AB", "BA")):
        pid = store.add_participant("human", f"P{k}")
        cal = rng.normal(size=(4, 128)).astype(np.float32) + k
        for phase in order:
            kind = {"A": "directional", "B": "orbit"}[phase]
            s = store.start_session(pid, phase, kind, study_id=study)
            if phase == order[0]:
                store.add_calibration(s, "directional", {}, cal, target_labels=np.arange(4))
            eps = rollout("nav", itf, user, 3 + k, rng)
            for e in eps:
                e.meta["interface_kind"] = kind
            store.add_episodes(eps, s)
            for item, v in (("q1", 2 + k), ("q2", 5)):
                store.add_survey_response(s, item, value=v + (phase == "B"))
            want[(k, kind)] = [e.success for e in eps]
        want[(k, "cal")] = cal
        store.add_episodes(
            rollout("nav", itf, user, 2, rng),
            store.start_session(pid, "A", "directional", study_id=other),
        )
    data = load_study(store, "hand_built")
    # Default: the newest study with both interfaces ("unrelated" is newer but directional only).
    assert load_study(store).name == "hand_built"
    assert [p.label for p in data.participants] == ["P0", "P1"]
    assert [p.order for p in data.participants] == [("A", "B"), ("B", "A")]
    np.testing.assert_array_equal(data.reference_features, ref)
    assert data.items == ("q1", "q2") and not data.simulated
    for k, p in enumerate(data.participants):
        for kind in ("directional", "orbit"):
            assert [e.success for e in p.episodes[kind]] == want[(k, kind)]
        np.testing.assert_array_equal(p.calibration_features, want[(k, "cal")])
        assert p.survey == {"directional": {"q1": 2 + k, "q2": 5}, "orbit": {"q1": 3 + k, "q2": 6}}
    res = compute_results(data, AnalysisConfig(window=2))
    dist = [r.command_distance for r in res.participants]
    for k in range(2):
        assert dist[k] == pytest.approx(
            float(np.linalg.norm(want[(k, "cal")].mean(0) - ref.mean(0))), rel=1e-5
        )
    q1 = res.survey[0]
    assert q1.means == {"directional": 2.5, "orbit": 3.5} and q1.n == 2 and np.isnan(q1.p)


def test_simulate_study_set_overrides_are_typed_like_the_config_fields():
    from server.cli.study import _parse_overrides

    got = _parse_overrides(
        ["batch_size=128", "lr=1e-3", "greedy=true", "history_encoder_steps=1250"]
    )
    assert got == {"batch_size": 128, "lr": 1e-3, "greedy": True, "history_encoder_steps": 1250}
    assert _parse_overrides(["history_encoder_steps=none"]) == {"history_encoder_steps": None}
    for bad in (["batch_size"], ["nope=1"], ["greedy=maybe"], ["batch_size=1.5"]):
        with pytest.raises(ValueError):
            _parse_overrides(bad)
