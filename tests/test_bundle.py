"""The bundle format: every validation error names its field and place; round trips keep values."""

from __future__ import annotations

import gzip
import json
from typing import Any

import numpy as np
import pytest

from backend.demonstrations import (
    BundleError,
    BundleTooLargeError,
    bundle_to_dict,
    decode_bundle_bytes,
    parse_bundle,
    read_bundle,
    write_bundle,
)


def _without_unknown(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k != "future_key"}


def test_round_trip_keeps_every_value(bundle_doc: dict[str, Any]) -> None:
    demo = parse_bundle(bundle_doc)
    assert bundle_to_dict(demo) == _without_unknown(bundle_doc)
    # lost frames stay lost: whole-null frames stay null, partial nulls stay partial
    assert demo.robot_joints.lost.sum() == 2
    assert np.isnan(demo.robot_joints.frames[62, 0]) and not demo.robot_joints.lost[62]


def test_trials_split_on_trial_start(bundle_doc: dict[str, Any]) -> None:
    trials = parse_bundle(bundle_doc).trials()
    assert [(t.index, t.start_s) for t in trials] == [(0, 0.0), (1, 6.0)]
    assert trials[1].end_s == pytest.approx(max(143 / 20.0, 0.5 + 90 / 15.0))


@pytest.mark.parametrize("suffix", [".json", ".json.gz"])
def test_file_round_trip(tmp_path, bundle_doc: dict[str, Any], suffix: str) -> None:
    path = write_bundle(parse_bundle(bundle_doc), tmp_path / f"s{suffix}")
    if suffix.endswith(".gz"):
        assert path.read_bytes()[:2] == b"\x1f\x8b"
    assert bundle_to_dict(read_bundle(path)) == _without_unknown(bundle_doc)


def _set(doc: dict[str, Any], path: list[Any], value: Any) -> None:
    for key in path[:-1]:
        doc = doc[key]
    if value is _DELETE:
        del doc[path[-1]]
    else:
        doc[path[-1]] = value


_DELETE = object()

CASES = [
    (
        ["robot_joints", "frames", 12],
        [0.1] * 11,
        "robot_joints.frames[12]: expected 12 numbers, got 11",
    ),
    (
        ["robot_joints", "frames", 3, 4],
        "x",
        "robot_joints.frames[3][4]: expected a number or null, got a string",
    ),
    (
        ["robot_joints", "frames", 3, 4],
        True,
        "robot_joints.frames[3][4]: expected a number or null, got a boolean",
    ),
    (
        ["child_joints", "frames", 0],
        {"a": 1},
        "child_joints.frames[0]: expected 12 numbers, got an object",
    ),
    (["child_joints", "rate_hz"], 0, "child_joints.rate_hz: must be positive, got 0"),
    (["robot_joints", "t0"], _DELETE, "robot_joints.t0: required number is missing"),
    (
        ["format"],
        "tlfd.demonstration/2",
        "format: expected 'tlfd.demonstration/1', got 'tlfd.demonstration/2'",
    ),
    (["session", "id"], "", "session.id: must not be empty"),
    (["session", "participant"], 3, "session.participant: expected a string, got a number"),
    (["joint_channels", 0], "left_hand_x", "joint_channels: expected exactly"),
    (["robot_phrases", 1, "end"], 1.0, "robot_phrases[1].end: ends (1) before it starts (5.5)"),
    (["child_phrases", 0, "text"], None, "child_phrases[0].text: required string is missing"),
    (["events", 1, "t"], -1.0, "events[1].t: -1 is earlier than the event before it (0)"),
    (["events", 1, "value"], 7, "events[1].value: prompt_level must be an integer 1-4, got 7"),
    (
        ["events", 4, "value"],
        3,
        "events[4].value: reward must name the reward as a string, got a number",
    ),
    (["events", 0, "type"], _DELETE, "events[0].type: required string is missing"),
    (
        ["annotations", "trials", 0, "response"],
        "sung",
        "annotations.trials[0].response: expected 'verbal' or 'gestural'",
    ),
    (
        ["annotations", "actions", 0, "end"],
        0.5,
        "annotations.actions[0].end: ends (0.5) before it starts (1)",
    ),
    (["events"], _DELETE, "events: required field is missing"),
    (["robot_phrases"], {}, "robot_phrases: expected an array, got an object"),
]


@pytest.mark.parametrize(
    ("path", "value", "message"), CASES, ids=[".".join(map(str, c[0])) for c in CASES]
)
def test_validation_error_names_field_and_place(bundle_doc, path, value, message) -> None:
    _set(bundle_doc, path, value)
    with pytest.raises(BundleError) as info:
        parse_bundle(bundle_doc)
    assert str(info.value).startswith(message)


def test_nan_and_infinity_are_refused(bundle_doc) -> None:
    raw = json.dumps(bundle_doc).replace('"frames": [[', '"frames": [[NaN, ', 1)
    with pytest.raises(BundleError, match="NaN is not JSON"):
        decode_bundle_bytes(raw.encode())
    raw = json.dumps(bundle_doc).replace('"t0": 0.0', '"t0": Infinity', 1)
    with pytest.raises(BundleError, match="Infinity is not JSON"):
        decode_bundle_bytes(raw.encode())


def test_not_json_says_where() -> None:
    with pytest.raises(BundleError, match=r"not valid JSON: .* line 1 column"):
        decode_bundle_bytes(b'{"format": ')


def test_size_limits_plain_and_gzip_bomb(bundle_doc) -> None:
    raw = json.dumps(bundle_doc).encode()
    with pytest.raises(BundleTooLargeError):
        decode_bundle_bytes(raw, max_bytes=100)
    bomb = gzip.compress(b"[" + b"0," * 5_000_000 + b"0]")
    assert len(bomb) < 100_000
    with pytest.raises(BundleTooLargeError, match="decompressed"):
        decode_bundle_bytes(bomb, max_bytes=1_000_000)
    assert bundle_to_dict(
        decode_bundle_bytes(gzip.compress(raw), max_bytes=len(raw))
    ) == _without_unknown(bundle_doc)


def test_corrupt_gzip_is_refused() -> None:
    with pytest.raises(BundleError, match="corrupt gzip"):
        decode_bundle_bytes(b"\x1f\x8b" + b"garbage" * 10)
