"""The message models: frozen, strict, finite, shaped; topics; checked-in JSON Schemas."""

from __future__ import annotations

import base64
import inspect
import json
import math
import re
import shutil
import types
import typing
from pathlib import Path
from typing import Annotated, Any

import jsonschema
import msgpack
import numpy as np
import pydantic
import pytest
import zenoh
from pydantic.fields import FieldInfo

from bris.schemas import messages as m
from bris.schemas import registry
from bris.schemas.base import ArraySpec, Frozen, Header, Message
from bris.schemas.topics import (
    NAME_SLOT,
    Topics,
    liveliness_key,
    liveliness_pattern,
    service_from_liveliness_key,
)
from bris.shared import codec
from tests import bus_samples as samples

MESSAGE_TYPES = registry.message_types()
NON_FINITE = [math.nan, math.inf, -math.inf]


def _nested_examples() -> dict[type[Frozen], Frozen]:
    """An example of every Frozen model that is not itself a message."""
    linear = samples.example(m.LinearAxesState)
    health = samples.example(m.ServiceHealth)
    assert isinstance(linear, m.LinearAxesState)
    assert isinstance(health, m.ServiceHealth)
    return {
        Header: samples.header(),
        m.AxisState: linear.fob_insertion,
        m.StreamHealth: health.streams[0],
    }


ALL_EXAMPLES: dict[type[Frozen], Frozen] = {
    **{t: samples.example(t) for t in MESSAGE_TYPES},
    **_nested_examples(),
}


def _ids(values: list[type[Any]]) -> list[str]:
    return [v.__name__ for v in values]


def _is_union(annotation: Any) -> bool:
    return typing.get_origin(annotation) in (typing.Union, types.UnionType)


def _union_members(annotation: Any) -> list[Any]:
    """The members of ``X | None`` (or just ``X``), each stripped of ``Annotated``."""
    members = typing.get_args(annotation) if _is_union(annotation) else (annotation,)
    return [typing.get_args(a)[0] if typing.get_origin(a) is Annotated else a for a in members]


def _array_spec(info: FieldInfo) -> ArraySpec | None:
    candidates = list(info.metadata)
    if _is_union(info.annotation):
        for member in typing.get_args(info.annotation):
            if typing.get_origin(member) is Annotated:
                candidates += member.__metadata__
    return next((c for c in candidates if isinstance(c, ArraySpec)), None)


def _fields_where(predicate: Any) -> list[tuple[type[Frozen], str]]:
    return [
        (model, name)
        for model in ALL_EXAMPLES
        for name, info in model.model_fields.items()
        if predicate(info)
    ]


FLOAT_FIELDS = _fields_where(lambda info: float in _union_members(info.annotation))
ARRAY_FIELDS = _fields_where(lambda info: _array_spec(info) is not None)


def _replace(example: Frozen, **changes: Any) -> dict[str, Any]:
    """The example's fields (Python objects, not re-validated) with some changed."""
    data = {name: getattr(example, name) for name in type(example).model_fields}
    data.update(changes)
    return data


def _rejects(model: type[Frozen], data: dict[str, Any]) -> pydantic.ValidationError:
    with pytest.raises(pydantic.ValidationError) as caught:
        model.model_validate(data)
    return caught.value


# --- frozen, strict ---------------------------------------------------------------------------


def test_examples_cover_every_message_type() -> None:
    assert set(samples.example_types()) == set(MESSAGE_TYPES)
    assert len(MESSAGE_TYPES) >= 22  # the issue names them; later issues only add


@pytest.mark.parametrize("model", list(ALL_EXAMPLES), ids=_ids(list(ALL_EXAMPLES)))
def test_frozen_and_forbids_extra(model: type[Frozen]) -> None:
    example = ALL_EXAMPLES[model]
    assert model.model_config.get("frozen") is True
    assert model.model_config.get("extra") == "forbid"
    assert model.model_config.get("allow_inf_nan") is False
    first_field = next(iter(model.model_fields))
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        setattr(example, first_field, getattr(example, first_field))
    error = _rejects(model, _replace(example, not_a_field=1))
    assert [e["type"] for e in error.errors()] == ["extra_forbidden"]
    # The unchanged fields validate: the rejection was the extra field alone.
    assert model.model_validate(_replace(example)) == example


def test_every_message_model_in_messages_module_has_a_topic() -> None:
    defined = {
        obj
        for obj in vars(m).values()
        if inspect.isclass(obj) and issubclass(obj, Message) and obj is not Message
    }
    assert defined == set(MESSAGE_TYPES)
    for topic in Topics.all():
        assert topic.model in MESSAGE_TYPES, topic.path


# --- finite numbers -------------------------------------------------------------------------


def test_float_and_array_fields_are_found() -> None:
    # Guards the generic tests below against finding nothing to test.
    assert (Header, "stamp_ns") not in FLOAT_FIELDS
    assert (m.SimTruth, "tip_carina_distance_m") in FLOAT_FIELDS
    assert (m.AxisState, "position_m") in FLOAT_FIELDS
    assert (m.Backbone, "points_m") in ARRAY_FIELDS
    assert (m.AirwayAssessment, "lumen_center_px") in ARRAY_FIELDS
    assert (m.TipReference, "position_m") in ARRAY_FIELDS
    assert (m.AirwayAssessment, "carina_distance_m") in FLOAT_FIELDS
    assert len(FLOAT_FIELDS) >= 15
    assert len(ARRAY_FIELDS) >= 15


@pytest.mark.parametrize("bad", NON_FINITE, ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(
    ("model", "field"), FLOAT_FIELDS, ids=[f"{t.__name__}.{f}" for t, f in FLOAT_FIELDS]
)
def test_non_finite_float_rejected(model: type[Frozen], field: str, bad: float) -> None:
    error = _rejects(model, _replace(ALL_EXAMPLES[model], **{field: bad}))
    assert error.errors()[0]["loc"][0] == field


@pytest.mark.parametrize("bad", NON_FINITE, ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(
    ("model", "field"), ARRAY_FIELDS, ids=[f"{t.__name__}.{f}" for t, f in ARRAY_FIELDS]
)
def test_non_finite_array_element_rejected(model: type[Frozen], field: str, bad: float) -> None:
    example = ALL_EXAMPLES[model]
    spec = _array_spec(model.model_fields[field])
    assert spec is not None
    value = getattr(example, field)
    spoiled = np.zeros(spec.shape) if value is None else np.array(value, dtype=float)
    spoiled.flat[-1] = bad
    error = _rejects(model, _replace(example, **{field: spoiled}))
    assert "NaN or infinity" in str(error)


@pytest.mark.parametrize("bad", NON_FINITE, ids=["nan", "inf", "-inf"])
def test_non_finite_joystick_axis_rejected(bad: float) -> None:
    _rejects(m.JoystickState, _replace(samples.example(m.JoystickState), axes=(0.0, bad, 0.0)))


# --- shapes ---------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(47, 3), (48, 2), (49, 3), (3, 48), (144,), (48, 3, 1)])
def test_backbone_must_be_48_by_3(shape: tuple[int, ...]) -> None:
    error = _rejects(m.Backbone, {"header": samples.header(), "points_m": np.zeros(shape)})
    assert "shape" in str(error)


def test_backbone_accepts_nested_lists_of_48_by_3() -> None:
    points = samples.backbone_points().tolist()
    message = m.Backbone(header=samples.header(), points_m=points)
    assert message.points_m.shape == (48, 3)
    assert message.points_m.dtype == np.dtype("<f8")
    np.testing.assert_array_equal(message.points_m, np.array(points))


def test_array_of_non_numbers_rejected() -> None:
    _rejects(
        m.TipState,
        {"header": samples.header(), "position_m": ["a", "b", "c"], "velocity_m_s": [0, 0, 0]},
    )


def test_tendon_state_needs_four_error_bytes() -> None:
    example = samples.example(m.TendonState)
    _rejects(m.TendonState, _replace(example, hardware_error=(0, 0, 0)))
    _rejects(m.TendonState, _replace(example, hardware_error=(0, 0, 0, 256)))


# --- ranges ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("axes", "ok"),
    [((1.0, -1.0, 0.0), True), ((1.01, 0.0, 0.0), False), ((0.0, -1.01, 0.0), False)],
)
def test_joystick_axes_in_unit_range(axes: tuple[float, float, float], ok: bool) -> None:
    data = _replace(samples.example(m.JoystickState), axes=axes)
    if ok:
        assert m.JoystickState.model_validate(data).axes == axes
    else:
        _rejects(m.JoystickState, data)


@pytest.mark.parametrize(
    ("throttle", "ok"), [(0.0, True), (1.0, True), (-0.01, False), (1.01, False)]
)
def test_joystick_throttle_in_zero_one(throttle: float, ok: bool) -> None:
    data = _replace(samples.example(m.JoystickState), throttle=throttle)
    if ok:
        assert m.JoystickState.model_validate(data).throttle == throttle
    else:
        _rejects(m.JoystickState, data)


def test_joystick_hat_and_buttons_bounded() -> None:
    example = samples.example(m.JoystickState)
    _rejects(m.JoystickState, _replace(example, hat=(2, 0)))
    _rejects(m.JoystickState, _replace(example, buttons=(False,) * 33))
    _rejects(m.JoystickState, _replace(example, axes=(0.0, 0.0)))


@pytest.mark.parametrize(
    ("confidence", "ok"), [(0.0, True), (1.0, True), (-0.1, False), (1.1, False)]
)
def test_assessment_confidence_in_zero_one(confidence: float, ok: bool) -> None:
    data = _replace(samples.example(m.AirwayAssessment), confidence=confidence)
    if ok:
        assert m.AirwayAssessment.model_validate(data).confidence == confidence
    else:
        _rejects(m.AirwayAssessment, data)


def test_assessment_distance_non_negative_or_unknown() -> None:
    example = samples.example(m.AirwayAssessment)
    _rejects(m.AirwayAssessment, _replace(example, carina_distance_m=-0.001))
    unknown = m.AirwayAssessment.model_validate(
        _replace(example, carina_distance_m=None, lumen_center_px=None, misalignment_px=None)
    )
    assert unknown.carina_distance_m is None


@pytest.mark.parametrize(
    ("torques", "ok"),
    [([0.0, 0.0, 0.0, 0.0], True), ([0.1, 0.0, 2.0, 0.3], True), ([0.1, -0.01, 0.0, 0.0], False)],
)
def test_tendon_command_torque_non_negative(torques: list[float], ok: bool) -> None:
    data = {"header": samples.header(), "torque_nm": torques}
    if ok:
        np.testing.assert_array_equal(m.TendonCommand.model_validate(data).torque_nm, torques)
    else:
        assert ">= 0.0" in str(_rejects(m.TendonCommand, data))


@pytest.mark.parametrize(
    ("quaternion", "ok"),
    [
        ([0.0, 0.0, 0.0, 1.0], True),
        ([0.5, 0.5, 0.5, 0.5], True),
        ([0.0, 0.0, 0.0, 0.9], False),
        ([0.0, 0.0, 0.0, 0.0], False),
        ([0.6, 0.6, 0.6, 0.6], False),
        ([0.0, 0.0, 0.0, -1.5], False),
    ],
)
def test_arm_orientation_is_a_unit_quaternion(quaternion: list[float], ok: bool) -> None:
    data = _replace(samples.example(m.ArmState), orientation_xyzw=np.array(quaternion))
    if ok:
        m.ArmState.model_validate(data)
    else:
        _rejects(m.ArmState, data)


def test_an_arm_state_recorded_before_at_waypoint_still_decodes() -> None:
    sample = samples.example(m.ArmState).model_copy(update={"at_waypoint": "face"})
    fields = codec.unpack(codec.encode(sample))
    assert fields.pop("at_waypoint") == "face"
    old = msgpack.packb(fields, use_bin_type=True)  # the wire form without the field
    decoded = codec.decode(m.ArmState, old)
    assert decoded.at_waypoint is None and decoded.waypoint == sample.waypoint


@pytest.mark.parametrize(
    ("encoding", "data", "ok"),
    [
        (m.ImageEncoding.JPEG, samples.JPEG_BYTES, True),
        (m.ImageEncoding.PNG, samples.PNG_BYTES, True),
        (m.ImageEncoding.JPEG, samples.PNG_BYTES, False),
        (m.ImageEncoding.PNG, samples.JPEG_BYTES, False),
        (m.ImageEncoding.JPEG, b"", False),
        (m.ImageEncoding.JPEG, b"\xff", False),
    ],
)
def test_image_magic_bytes_match_encoding(encoding: m.ImageEncoding, data: bytes, ok: bool) -> None:
    fields = _replace(samples.example(m.ImageFrame), encoding=encoding, data=data)
    if ok:
        assert m.ImageFrame.model_validate(fields).data == data
    else:
        assert "does not start like" in str(_rejects(m.ImageFrame, fields))


def test_image_size_bounded() -> None:
    example = samples.example(m.ImageFrame)
    _rejects(m.ImageFrame, _replace(example, width_px=0))
    _rejects(m.ImageFrame, _replace(example, height_px=8193))
    _rejects(m.ImageFrame, _replace(example, data=m.JPEG_MAGIC + bytes(m.MAX_IMAGE_BYTES)))


@pytest.mark.parametrize(
    ("fields", "ok"),
    [
        ({"mode": m.AxisMode.POSITION, "position_m": 0.1}, True),
        ({"mode": m.AxisMode.POSITION, "velocity_m_s": 0.01}, False),
        ({"mode": m.AxisMode.VELOCITY, "velocity_m_s": -0.01}, True),
        ({"mode": m.AxisMode.VELOCITY, "position_m": 0.1}, False),
        ({"mode": m.AxisMode.STOP}, True),
        ({"mode": m.AxisMode.HOME}, True),
    ],
)
def test_linear_axis_command_fields_for_mode(fields: dict[str, Any], ok: bool) -> None:
    data = {"header": samples.header(), "axis": m.AxisId.ET_ADVANCE, **fields}
    if ok:
        assert m.LinearAxisCommand.model_validate(data).mode is fields["mode"]
    else:
        assert "needs" in str(_rejects(m.LinearAxisCommand, data))


@pytest.mark.parametrize(
    ("fields", "ok"),
    [
        ({"mode": "position", "position_m": [0, 0, 0.2]}, True),
        ({"mode": "position", "velocity_m_s": [0, 0, 0.01]}, False),
        ({"mode": "velocity", "velocity_m_s": [0, 0, 0.01]}, True),
        ({"mode": "velocity", "position_m": [0, 0, 0.2]}, False),
        ({"mode": "hold", "position_m": [0, 0, 0.2]}, False),
    ],
)
def test_tip_reference_fields_for_mode(fields: dict[str, Any], ok: bool) -> None:
    data = {"header": samples.header(), **fields}
    if ok:
        assert m.TipReference.model_validate(data).mode == fields["mode"]
    else:
        _rejects(m.TipReference, data)


def test_header_fields_bounded() -> None:
    good = {"source": "svc", "seq": 0, "stamp_ns": 0}
    Header.model_validate(good)
    for change in (
        {"source": ""},
        {"source": "x" * 65},
        {"seq": -1},
        {"stamp_ns": -1},
        {"mono_ns": -1},
    ):
        _rejects(Header, {**good, **change})


# --- arrays: read-only, private, comparable -------------------------------------------------


def test_arrays_are_read_only_after_validation() -> None:
    message = samples.backbone()
    assert not message.points_m.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        message.points_m[0, 0] = 1.0


def test_model_does_not_alias_the_callers_array() -> None:
    points = samples.backbone_points()
    message = m.Backbone(header=samples.header(), points_m=points)
    points[0, 0] = 42.0
    assert message.points_m[0, 0] == 0.0
    assert not np.shares_memory(message.points_m, points)
    assert points.flags.writeable  # the caller's array is left as it was


def test_model_does_not_alias_a_read_only_view_of_the_callers_array() -> None:
    points = samples.backbone_points()
    view = points.view()
    view.flags.writeable = False
    message = m.Backbone(header=samples.header(), points_m=view)
    points[0, 0] = 42.0  # still writeable through the base
    assert message.points_m[0, 0] == 0.0


def test_non_contiguous_array_is_copied_contiguous() -> None:
    wide = np.zeros((48, 6))
    message = m.Backbone(header=samples.header(), points_m=wide[:, ::2])
    assert message.points_m.flags.c_contiguous
    assert not message.points_m.flags.writeable


def test_equality_with_arrays() -> None:
    a, b = samples.backbone(), samples.backbone()
    assert a == b
    assert not a.__ne__(b)
    moved = m.Backbone(header=a.header, points_m=a.points_m + 1e-9)
    assert a != moved
    assert a != samples.backbone(seq=1)  # header differs
    assert a != samples.example(m.TipState)
    assert a != "backbone"
    optional_none = m.AirwayAssessment.model_validate(
        _replace(samples.example(m.AirwayAssessment), lumen_center_px=None)
    )
    assert optional_none != samples.example(m.AirwayAssessment)
    with pytest.raises(TypeError):
        hash(a)


def test_nested_tuple_equality() -> None:
    health = samples.example(m.ServiceHealth)
    assert health == samples.example(m.ServiceHealth)
    assert isinstance(health, m.ServiceHealth)
    fewer = health.model_copy(update={"streams": health.streams[:1]})
    assert health != fewer


# --- topics and keys ------------------------------------------------------------------------

KEY_SEGMENT = r"[a-z][a-z0-9_]*"


def test_every_topic_key_is_bris_rig_domain_name() -> None:
    pattern = re.compile(rf"^bris/rig1/{KEY_SEGMENT}(/{KEY_SEGMENT})+$")
    for topic in Topics.all():
        key = topic.key("rig1", "svc" if NAME_SLOT in topic.path else None)
        assert pattern.match(key), key


def test_topic_paths_are_unique_and_never_overlap() -> None:
    topics = list(Topics.all())
    paths = [t.path for t in topics]
    assert len(paths) == len(set(paths))
    patterns = [zenoh.KeyExpr(t.key_pattern("rig1")) for t in topics]
    alive = zenoh.KeyExpr(liveliness_pattern("rig1"))
    for i, a in enumerate(patterns):
        assert not a.intersects(alive), str(a)
        for b in patterns[i + 1 :]:
            assert not a.intersects(b), f"{a} and {b} overlap"


def test_topic_key_and_name_slot() -> None:
    assert Topics.BACKBONE.key("rig7") == "bris/rig7/sense/backbone"
    assert Topics.HEALTH.key("rig7", "mpc") == "bris/rig7/health/mpc"
    assert Topics.HEALTH.key_pattern("rig7") == "bris/rig7/health/*"
    assert Topics.BACKBONE.key_pattern("rig7") == Topics.BACKBONE.key("rig7")
    with pytest.raises(ValueError, match="name"):
        Topics.HEALTH.key("rig7")
    with pytest.raises(ValueError, match="name"):
        Topics.BACKBONE.key("rig7", "mpc")


def test_liveliness_keys() -> None:
    key = liveliness_key("rig1", "mpc")
    assert key == "bris/rig1/alive/mpc"
    assert zenoh.KeyExpr(liveliness_pattern("rig1")).intersects(zenoh.KeyExpr(key))
    assert service_from_liveliness_key(key) == "mpc"


def test_schema_ids() -> None:
    assert m.Backbone.schema_name() == "bris.Backbone"
    assert m.Backbone.schema_id() == "bris.Backbone/1"
    ids = [t.schema_id() for t in MESSAGE_TYPES]
    assert len(ids) == len(set(ids))
    for model in MESSAGE_TYPES:
        assert re.fullmatch(r"bris\.[A-Z][A-Za-z]+/[1-9][0-9]*", model.schema_id())
        assert registry.model_for_schema_id(model.schema_id()) is model
    assert registry.model_for_schema_id("bris.Backbone/2") is None
    assert registry.model_for_schema_id("bris.Nothing/1") is None


# --- JSON Schemas ---------------------------------------------------------------------------


def test_checked_in_json_schemas_match_the_models() -> None:
    """The drift test: run `bris schemas generate` and commit when this fails."""
    assert registry.stale_json_schemas() == []
    names = sorted(p.name for p in registry.JSON_DIR.glob("*.json"))
    assert names == sorted(f"{t.schema_name()}.json" for t in MESSAGE_TYPES)


def test_drift_is_detected(tmp_path: Path) -> None:
    written = registry.write_json_schemas(tmp_path)
    assert len(written) == len(MESSAGE_TYPES)
    assert registry.stale_json_schemas(tmp_path) == []

    edited = tmp_path / "bris.Backbone.json"
    schema = json.loads(edited.read_text())
    schema["properties"]["points_m"]["minItems"] = 47
    edited.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
    assert registry.stale_json_schemas(tmp_path) == ["bris.Backbone.json"]

    (tmp_path / "bris.TipState.json").unlink()
    (tmp_path / "bris.Retired.json").write_text("{}\n")
    assert registry.stale_json_schemas(tmp_path) == [
        "bris.Backbone.json",
        "bris.Retired.json",
        "bris.TipState.json",
    ]


def test_checked_in_schemas_are_what_generation_writes(tmp_path: Path) -> None:
    shutil.copytree(registry.JSON_DIR, tmp_path / "json")
    registry.write_json_schemas(tmp_path / "json")
    for path in (tmp_path / "json").glob("*.json"):
        assert path.read_text() == (registry.JSON_DIR / path.name).read_text(), path.name


def _checked_in_schema(model: type[Message]) -> dict[str, Any]:
    schema: dict[str, Any] = json.loads(registry.schema_path(model).read_text(encoding="utf-8"))
    return schema


@pytest.mark.parametrize("model", MESSAGE_TYPES, ids=_ids(MESSAGE_TYPES))
def test_json_schema_is_valid_draft_2020_12_and_accepts_an_example(model: type[Message]) -> None:
    schema = _checked_in_schema(model)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$id"] == model.schema_id()
    assert schema["additionalProperties"] is False
    validator = jsonschema.Draft202012Validator(schema)
    dumped = samples.example(model).model_dump(mode="json")
    json.dumps(dumped)  # plain JSON
    errors = [e.message for e in validator.iter_errors(dumped)]
    assert errors == []
    assert not validator.is_valid({**dumped, "not_a_field": 1})
    without_header = {k: v for k, v in dumped.items() if k != "header"}
    assert not validator.is_valid(without_header)


def test_json_schema_checks_shapes_and_ranges() -> None:
    backbone = jsonschema.Draft202012Validator(_checked_in_schema(m.Backbone))
    dumped = samples.backbone().model_dump(mode="json")
    assert backbone.is_valid(dumped)
    assert not backbone.is_valid({**dumped, "points_m": dumped["points_m"][:47]})
    assert not backbone.is_valid({**dumped, "points_m": [p[:2] for p in dumped["points_m"]]})
    joystick = jsonschema.Draft202012Validator(_checked_in_schema(m.JoystickState))
    dumped = samples.example(m.JoystickState).model_dump(mode="json")
    assert not joystick.is_valid({**dumped, "throttle": 1.5})


def test_image_bytes_are_standard_base64_in_json() -> None:
    image = samples.example(m.ImageFrame)
    assert isinstance(image, m.ImageFrame)
    dumped = image.model_dump(mode="json")
    assert base64.b64decode(dumped["data"], validate=True) == samples.JPEG_BYTES
    assert "-" not in dumped["data"] and "_" not in dumped["data"]  # not the URL-safe alphabet
    assert image.model_dump()["data"] == samples.JPEG_BYTES  # Python (and msgpack): raw bytes
    assert json.loads(image.model_dump_json())["data"] == dumped["data"]
    schema = _checked_in_schema(m.ImageFrame)
    assert schema["properties"]["data"]["contentEncoding"] == "base64"
