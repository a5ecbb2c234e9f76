"""Study protocols: the shipped files load and validate; bad files give clear errors."""

from __future__ import annotations

import json

import pytest

from studies.protocol import (
    PAPER_FREE_TEXT,
    PAPER_LIKERT_ITEMS,
    ProtocolError,
    available_protocols,
    load_protocol,
    parse_protocol,
)


def test_shipped_protocols_match_the_paper():
    assert {"offline_collection", "user_study"} <= set(available_protocols())
    off = load_protocol("offline_collection")
    (collect,) = off.phases
    assert (collect.interface, collect.episodes, collect.sessions, collect.calibrate) == (
        "directional",
        100,
        12,
        "each_session",
    )
    assert off.calibration.frames_per_target == 20 and off.calibration.directions == (
        "left",
        "right",
        "top",
        "bottom",
    )
    plan = off.plan(off.order_for(0))
    assert len(plan) == 12 and all(b.fresh_calibration and b.needs_calibration for b in plan)
    assert off.total_episodes == 1200

    us = load_protocol("user_study")
    a, b = us.phases
    assert (a.interface, a.episodes, a.finetune) == ("directional", 100, False)
    assert (b.interface, b.episodes, b.finetune) == ("orbit", 200, True)
    assert us.counterbalance and us.orders() == [("A", "B"), ("B", "A")]
    assert [us.order_for(i) for i in range(4)] == [("A", "B"), ("B", "A"), ("A", "B"), ("B", "A")]
    assert (
        us.rewards.mode == "auto"
        and us.survey.likert == PAPER_LIKERT_ITEMS
        and us.survey.scale == 7
    )
    assert us.survey.free_text == (PAPER_FREE_TEXT,) and len(PAPER_LIKERT_ITEMS) == 8
    # B first: the calibration still happens at the start of the study, and A reuses it
    pb, pa = us.plan(("B", "A"))
    assert pb.needs_calibration and not pb.fresh_calibration
    assert pa.needs_calibration and not pa.fresh_calibration and pa.survey_after and pb.survey_after


def base() -> dict:
    return {"name": "t", "phases": [{"id": "A", "interface": "directional", "episodes": 3}]}


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda d: d.update(colour="blue"), "colour"),
        (lambda d: d["phases"][0].update(episodes=0), "phases.0.episodes"),
        (lambda d: d["phases"][0].update(interface="telepathy"), "phases.0.interface"),
        (
            lambda d: d["phases"][0].update(finetune=True),
            "finetune = true needs interface = 'orbit'",
        ),
        (lambda d: d["phases"].append(dict(d["phases"][0])), "phase ids must be unique"),
        (lambda d: d.update(phases=[]), "phases"),
        (lambda d: d.update(schema_version=2), "schema_version 2 is not supported"),
        (lambda d: d.update(rewards={"mode": "telepathy"}), "rewards.mode"),
        (lambda d: d.update(calibration={"directions": ["left", "left"]}), "distinct"),
    ],
)
def test_bad_protocols_are_refused_with_the_field_named(change, needle):
    d = base()
    change(d)
    with pytest.raises(ProtocolError) as e:
        parse_protocol(d, source="my.toml")
    assert needle in str(e.value) and "my.toml" in str(e.value)


def test_files_by_path_and_their_errors(tmp_path):
    good = tmp_path / "t.json"
    good.write_text(json.dumps(base()))
    assert load_protocol(good).phases[0].episodes == 3
    (tmp_path / "u.toml").write_text(
        'name = "t"\n[[phases]]\nid = "A"\ninterface = "orbit"\nepisodes = 2\n'
    )
    with pytest.raises(ProtocolError, match="must match the file name"):
        load_protocol(tmp_path / "u.toml")
    (tmp_path / "broken.toml").write_text("name = \n")
    with pytest.raises(ProtocolError, match="not valid TOML"):
        load_protocol(tmp_path / "broken.toml")
    with pytest.raises(ProtocolError, match="no protocol named .nope.*known: broken, t, u"):
        load_protocol("nope", directory=tmp_path)
    with pytest.raises(ProtocolError, match="not a permutation"):
        load_protocol(good).plan(("A", "B"))
