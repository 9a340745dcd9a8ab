"""docs/foxglove_layout.json reads only what a recording holds: every panel's topic is a channel
the recorder writes, and every plotted field is in that channel's schema."""

from __future__ import annotations

import json
import re

import foxglove

from flightd.harness import REPO_ROOT
from flightd.msgs import ControlState, MissionStatus, VehicleStatus
from flightd.record.jsonschema import json_schema
from flightd.record.publish import POLICIES_SCHEMA, Publisher
from flightd.record.task import DEFAULT_TOPICS
from flightd.tracking.core import TrackEstimate

SCHEMAS = {
    "/mission_status": json_schema(MissionStatus),
    "/control_state": json_schema(ControlState),
    "/vehicle_status": json_schema(VehicleStatus),
    "/target_estimate": json_schema(TrackEstimate),
    "/policies": POLICIES_SCHEMA,
}


def _topics_of_a_recording() -> set[str]:
    pub = Publisher(foxglove.Context())
    fixed = {ch.topic() for ch in (pub.ch_tf, pub.ch_pose, pub.ch_image, pub.ch_calib, pub.ch_annot)}
    fixed |= {ch.topic() for ch in (pub.ch_tof, pub.ch_scene, pub.ch_log)}
    return fixed | {f"/{t}" for t in DEFAULT_TOPICS} | {"/policies", "/clock"}


def test_every_topic_and_plotted_field_of_the_layout_exists():
    layout = json.loads((REPO_ROOT / "docs/foxglove_layout.json").read_text())
    topics = _topics_of_a_recording()
    cfg = layout["configById"]
    image = cfg["Image!camera"]["imageMode"]
    assert {image["imageTopic"], image["calibrationTopic"], *image["annotations"]} <= topics
    assert set(cfg["3D!scene"]["topics"]) <= topics
    paths = [p["value"] for c in cfg.values() for p in c.get("paths", [])]
    assert len(paths) > 10
    for path in paths:
        m = re.match(r"(/[a-z_/]+)\.([a-z_]+)(.*)", path)
        assert m is not None, path
        topic, field, rest = m.groups()
        assert topic in topics, path
        props = SCHEMAS[topic]["properties"]
        assert field in props, path
        if topic == "/policies":  # policies[:]{name=="..."}.a_norm
            inner = re.search(r"\}\.([a-z_]+)$", rest)
            assert inner is not None and inner.group(1) in props["policies"]["items"]["properties"], path
