"""One home for each constant that several parts rely on (issue 17, "the house", item 5)."""

from __future__ import annotations

import numpy as np

from interface.domains import DOMAINS, batch_domain_class
from interface.domains.base import MAX_STEPS
from interface.users.base import CALIBRATION_DIRECTIONS, CALIBRATION_TARGETS
from studies.protocol import SURVEY_ITEM_LENGTH, Protocol


def test_calibration_targets_have_one_definition():
    from server.live import calibration
    from server.recording import client

    assert client.DIRECTION_VECTORS is calibration.TARGET_POSITIONS
    for name, i in CALIBRATION_TARGETS.items():
        assert calibration.TARGET_LABELS[name] == i and client.ACTION_DIRECTION[i] == name
        assert np.array_equal(calibration.TARGET_POSITIONS[name], CALIBRATION_DIRECTIONS[i])


def test_every_domain_and_the_protocol_default_use_the_200_step_limit():
    assert MAX_STEPS == 200  # the paper's, in every domain
    for name in DOMAINS:
        assert batch_domain_class(name).max_steps == MAX_STEPS, name
    assert Protocol.model_fields["max_steps"].default == MAX_STEPS


def test_survey_items_are_cut_to_the_store_column():
    from studies.store.models import SurveyResponse

    assert SurveyResponse.__table__.c.item.type.length == SURVEY_ITEM_LENGTH


def test_the_server_serves_the_pages_from_the_web_package():
    import server.app
    import server.routers.participant
    from web import WEB_DIR

    assert server.app.WEB_DIR is WEB_DIR is server.routers.participant.WEB_DIR
    assert (WEB_DIR / "participant.html").is_file() and (WEB_DIR / "experimenter.html").is_file()
