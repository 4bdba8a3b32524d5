import json
import math

import pytest
from pydantic import ValidationError

from shared import schemas as s, topics as t
from tests.shared.samples import sample


@pytest.mark.parametrize("model", s.ALL_MODELS, ids=lambda m: m.__name__)
def test_every_model_exports_a_json_schema_with_the_envelope(model):
    schema = json.loads(s.json_schema(model))
    assert schema["type"] == "object"
    for field in ("schema_version", "stamp_ns", "seq"):
        assert field in schema["properties"], f"{model.__name__} lacks {field}"


def test_every_topic_has_a_sample_that_survives_json():
    for topic in t.ALL_TOPICS:
        if topic.kind == "query":
            continue
        msg = sample(topic)
        assert topic.model.model_validate_json(msg.model_dump_json()) == msg


@pytest.mark.parametrize("bad", [
    {"surge": math.nan}, {"yaw": math.inf}, {"surge": 1.01}, {"heave": -1.5}, {"unknown": 1},
    {"schema_version": 2}, {"seq": -1},
])
def test_command_rejects_what_must_never_reach_a_thruster(bad):
    with pytest.raises(ValidationError):
        s.Command(**bad)


def test_newer_schema_version_names_the_problem():
    with pytest.raises(ValidationError, match="schema_version"):
        s.Command.model_validate_json('{"schema_version": 5}')
    assert s.Command.SCHEMA_VERSION == 1 and s.Command().schema_version == 1


def test_keys_follow_the_naming_rule():
    assert t.CMD_PILOT.key("rov1") == "trepang/rov1/cmd/pilot"
    assert t.LOG.key("rov1", "vehicle_gateway") == "trepang/rov1/log/vehicle_gateway"
    assert t.health_key("rov1", "detector", "d-1") == "trepang/rov1/health/detector/d-1"
    assert t.topic_for_key("trepang/rov1/camera/forward") is t.CAMERA_FORWARD
    assert t.topic_for_key("trepang/rov1/log/x") is t.LOG
    assert t.topic_for_key("elsewhere/x") is None
    with pytest.raises(ValueError):
        t.CMD_PILOT.key("rov/1")
    with pytest.raises(ValueError):
        t.CMD_PILOT.key("*")
    names = [topic.name for topic in t.ALL_TOPICS]
    assert len(names) == len(set(names)), "two topics share a key"
