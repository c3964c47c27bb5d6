"""The demonstration bundle format ``tlfd.demonstration/1``: types, validation, reading, writing.

The format is specified in ``shared/spec/demonstration-format.md``. Validation is written by
hand rather than with pydantic because a bundle holds tens of thousands of joint frames: a
per-number model would be slow, and the errors must name the exact place
(``robot_joints.frames[812]: expected 12 numbers, got 11``).

In memory a joint stream is a float64 array ``(n_frames, 12)`` with NaN where tracking was
lost, plus a boolean mask of frames that were ``null`` whole, so a bundle exports back to the
same values it was imported with.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "tlfd.demonstration/1"
JOINT_CHANNELS: tuple[str, ...] = (
    "l_hand_x", "l_hand_y", "l_hand_z", "l_elbow_x", "l_elbow_y", "l_elbow_z",
    "r_hand_x", "r_hand_y", "r_hand_z", "r_elbow_x", "r_elbow_y", "r_elbow_z",
)  # fmt: skip
N_CHANNELS = len(JOINT_CHANNELS)
GZIP_MAGIC = b"\x1f\x8b"


class BundleError(ValueError):
    """A bundle that does not follow the format; ``path`` names where (``events[3].t``)."""

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        self.message = message
        super().__init__(f"{path}: {message}" if path else message)


class BundleTooLargeError(BundleError):
    """The bundle (or its decompressed content) exceeds the configured size limit."""


@dataclass(frozen=True)
class Phrase:
    """One recognised utterance, times in seconds from the session start."""

    start: float
    end: float
    text: str
    confidence: float | None = None


@dataclass(frozen=True)
class Event:
    """A button press on the wizard's console (``trial_start``, ``reward``, ``prompt_level``, ...)."""

    t: float
    type: str
    value: Any = None
    has_value: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class JointStream:
    """12-channel upper-body positions (metres, demonstrator's body frame) sampled at ``rate_hz``.

    ``frames[i]`` is at ``t0 + i / rate_hz``; NaN marks a lost number, ``lost[i]`` a frame that
    was ``null`` whole.
    """

    t0: float
    rate_hz: float
    frames: np.ndarray
    lost: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def times_s(self) -> np.ndarray:
        return self.t0 + np.arange(self.n_frames) / self.rate_hz

    @property
    def end_s(self) -> float:
        return self.t0 + self.n_frames / self.rate_hz if self.n_frames else self.t0

    def index_at(self, t_s: float) -> int:
        """Index of the first frame at or after ``t_s``, clipped to ``[0, n_frames]``."""
        return int(min(max(math.ceil((t_s - self.t0) * self.rate_hz - 1e-9), 0), self.n_frames))

    def window(self, start_s: float, end_s: float) -> np.ndarray:
        """Frames with ``start_s <= t < end_s``."""
        return self.frames[self.index_at(start_s) : self.index_at(end_s)]

    def resampled(self, rate_hz: float) -> JointStream:
        """The stream at ``rate_hz`` from the same ``t0``, to its last frame: linear interpolation
        per channel over the tracked samples; a sample whose nearest frame lost a number loses
        it too, so gaps stay gaps."""
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        n = self.n_frames
        if n == 0:
            return JointStream(self.t0, rate_hz, self.frames.copy(), self.lost.copy())
        t_old = np.arange(n) / self.rate_hz
        t_new = np.arange(int(np.floor(t_old[-1] * rate_hz + 1e-9)) + 1) / rate_hz
        frames = np.full((len(t_new), self.frames.shape[1]), np.nan)
        for c, channel in enumerate(self.frames.T):
            ok = np.isfinite(channel)
            if ok.any():
                frames[:, c] = np.interp(t_new, t_old[ok], channel[ok])
        nearest = np.minimum(np.rint(t_new * self.rate_hz).astype(np.int64), n - 1)
        frames[~np.isfinite(self.frames[nearest])] = np.nan
        return JointStream(self.t0, rate_hz, frames, self.lost[nearest].copy())

    @classmethod
    def empty(cls, rate_hz: float = 20.0) -> JointStream:
        return cls(0.0, rate_hz, np.zeros((0, N_CHANNELS)), np.zeros(0, dtype=bool))


@dataclass(frozen=True)
class TrialSpan:
    """A trial: from one ``trial_start`` event to the next (the last ends with the session)."""

    index: int
    start_s: float
    end_s: float


@dataclass
class SessionInfo:
    id: str
    participant: str
    wizard: str
    recorded_at: str | None = None
    notes: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Demonstration:
    """One recorded Wizard-of-Oz session, as the bundle holds it."""

    session: SessionInfo
    robot_joints: JointStream
    child_joints: JointStream
    robot_phrases: list[Phrase]
    child_phrases: list[Phrase]
    events: list[Event]
    annotations: dict[str, Any] | None = None

    @property
    def end_s(self) -> float:
        """The session's end: the last moment any stream, phrase or event covers."""
        ends = [self.robot_joints.end_s, self.child_joints.end_s]
        ends += [p.end for p in self.robot_phrases] + [p.end for p in self.child_phrases]
        ends += [e.t for e in self.events]
        return max(ends)

    def trials(self) -> list[TrialSpan]:
        starts = [e.t for e in self.events if e.type == "trial_start"]
        end = self.end_s
        bounds = [*starts, max(end, starts[-1])] if starts else []
        return [TrialSpan(i, bounds[i], bounds[i + 1]) for i in range(len(starts))]


# --------------------------------------------------------------------------- validation


def _is_number(v: Any) -> bool:
    return (type(v) is int or type(v) is float) and math.isfinite(v)


def _number(obj: dict[str, Any], key: str, path: str, *, optional: bool = False) -> float | None:
    if key not in obj or obj[key] is None:
        if optional:
            return None
        raise BundleError(f"{path}.{key}", "required number is missing")
    v = obj[key]
    if not _is_number(v):
        raise BundleError(f"{path}.{key}", f"expected a number, got {_kind(v)}")
    return float(v)


def _string(
    obj: dict[str, Any], key: str, path: str, *, optional: bool = False, non_empty: bool = False
) -> str | None:
    if key not in obj or obj[key] is None:
        if optional:
            return None
        raise BundleError(f"{path}.{key}", "required string is missing")
    v = obj[key]
    if not isinstance(v, str):
        raise BundleError(f"{path}.{key}", f"expected a string, got {_kind(v)}")
    if non_empty and not v.strip():
        raise BundleError(f"{path}.{key}", "must not be empty")
    return v


def _object(v: Any, path: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise BundleError(path, f"expected an object, got {_kind(v)}")
    return v


def _array(v: Any, path: str) -> list[Any]:
    if not isinstance(v, list):
        raise BundleError(path, f"expected an array, got {_kind(v)}")
    return v


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number" if math.isfinite(v) else "a non-finite number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return f"an array of {len(v)}"
    return "an object"


def _joint_stream(raw: Any, path: str) -> JointStream:
    obj = _object(raw, path)
    t0 = _number(obj, "t0", path)
    rate = _number(obj, "rate_hz", path)
    assert t0 is not None and rate is not None
    if rate <= 0:
        raise BundleError(f"{path}.rate_hz", f"must be positive, got {rate:g}")
    frames_raw = _array(obj.get("frames"), f"{path}.frames")
    n = len(frames_raw)
    frames = np.full((n, N_CHANNELS), np.nan)
    lost = np.zeros(n, dtype=bool)
    for i, frame in enumerate(frames_raw):
        if frame is None:
            lost[i] = True
            continue
        if type(frame) is not list or len(frame) != N_CHANNELS:
            got = f"{len(frame)}" if isinstance(frame, list) else _kind(frame)
            raise BundleError(f"{path}.frames[{i}]", f"expected {N_CHANNELS} numbers, got {got}")
        for j, v in enumerate(frame):
            if v is None:
                continue
            if not _is_number(v):
                raise BundleError(
                    f"{path}.frames[{i}][{j}]", f"expected a number or null, got {_kind(v)}"
                )
            frames[i, j] = v
    return JointStream(t0, rate, frames, lost)


def _phrases(raw: Any, path: str) -> list[Phrase]:
    out = []
    for i, item in enumerate(_array(raw, path)):
        p = f"{path}[{i}]"
        obj = _object(item, p)
        start, end = _number(obj, "start", p), _number(obj, "end", p)
        assert start is not None and end is not None
        if end < start:
            raise BundleError(f"{p}.end", f"ends ({end:g}) before it starts ({start:g})")
        text = _string(obj, "text", p)
        conf = _number(obj, "confidence", p, optional=True)
        out.append(Phrase(start, end, text or "", conf))
    return out


def _events(raw: Any, path: str) -> list[Event]:
    out: list[Event] = []
    for i, item in enumerate(_array(raw, path)):
        p = f"{path}[{i}]"
        obj = _object(item, p)
        t = _number(obj, "t", p)
        assert t is not None
        kind = _string(obj, "type", p, non_empty=True)
        assert kind is not None
        if out and t < out[-1].t:
            raise BundleError(
                f"{p}.t",
                f"{t:g} is earlier than the event before it ({out[-1].t:g}); events must be in time order",
            )
        value = obj.get("value")
        if kind == "prompt_level" and not (type(value) is int and 1 <= value <= 4):
            raise BundleError(f"{p}.value", f"prompt_level must be an integer 1-4, got {value!r}")
        if kind == "reward" and not isinstance(value, str):
            raise BundleError(
                f"{p}.value", f"reward must name the reward as a string, got {_kind(value)}"
            )
        extra = {k: v for k, v in obj.items() if k not in ("t", "type", "value")}
        out.append(Event(t, kind, value, "value" in obj, extra))
    return out


def _annotations(raw: Any, path: str) -> dict[str, Any]:
    obj = _object(raw, path)
    for i, tr in enumerate(_array(obj.get("trials", []), f"{path}.trials")):
        p = f"{path}.trials[{i}]"
        tro = _object(tr, p)
        if type(tro.get("index")) is not int or tro["index"] < 0:
            raise BundleError(
                f"{p}.index", f"expected a non-negative integer, got {_kind(tro.get('index'))}"
            )
        _string(tro, "skill", p)
        resp = _string(tro, "response", p, optional=True)
        if resp is not None and resp not in ("verbal", "gestural"):
            raise BundleError(f"{p}.response", f"expected 'verbal' or 'gestural', got {resp!r}")
    for i, act in enumerate(_array(obj.get("actions", []), f"{path}.actions")):
        p = f"{path}.actions[{i}]"
        ao = _object(act, p)
        start, end = _number(ao, "start", p), _number(ao, "end", p)
        assert start is not None and end is not None
        if end < start:
            raise BundleError(f"{p}.end", f"ends ({end:g}) before it starts ({start:g})")
        _string(ao, "skill", p)
        _string(ao, "behavior", p)
    return obj


def parse_bundle(doc: Any) -> Demonstration:
    """Validate a decoded bundle document and turn it into a :class:`Demonstration`."""
    root = _object(doc, "")
    fmt = root.get("format")
    if fmt != FORMAT:
        raise BundleError("format", f"expected {FORMAT!r}, got {fmt!r}")
    s = _object(root.get("session"), "session")
    session = SessionInfo(
        id=_string(s, "id", "session", non_empty=True) or "",
        participant=_string(s, "participant", "session", non_empty=True) or "",
        wizard=_string(s, "wizard", "session", non_empty=True) or "",
        recorded_at=_string(s, "recorded_at", "session", optional=True),
        notes=_string(s, "notes", "session", optional=True) or "",
        extra={
            k: v
            for k, v in s.items()
            if k not in ("id", "participant", "wizard", "recorded_at", "notes")
        },
    )
    channels = _array(root.get("joint_channels"), "joint_channels")
    if tuple(channels) != JOINT_CHANNELS:
        raise BundleError(
            "joint_channels",
            f"expected exactly {list(JOINT_CHANNELS)} in that order, got {channels}",
        )
    for key in ("robot_joints", "child_joints", "robot_phrases", "child_phrases", "events"):
        if key not in root:
            raise BundleError(key, "required field is missing")
    annotations = root.get("annotations")
    return Demonstration(
        session=session,
        robot_joints=_joint_stream(root["robot_joints"], "robot_joints"),
        child_joints=_joint_stream(root["child_joints"], "child_joints"),
        robot_phrases=_phrases(root["robot_phrases"], "robot_phrases"),
        child_phrases=_phrases(root["child_phrases"], "child_phrases"),
        events=_events(root["events"], "events"),
        annotations=None if annotations is None else _annotations(annotations, "annotations"),
    )


# --------------------------------------------------------------------------- decoding / encoding


def _refuse_constant(name: str) -> float:
    raise BundleError("", f"{name} is not JSON and is refused (use null for lost tracking)")


def decode_bundle_bytes(data: bytes, *, max_bytes: int | None = None) -> Demonstration:
    """Parse bundle bytes (plain JSON or gzip, detected by magic number) and validate them."""
    if data[:2] == GZIP_MAGIC:
        data = _gunzip_limited(data, max_bytes)
    elif max_bytes is not None and len(data) > max_bytes:
        raise BundleTooLargeError(
            "", f"bundle is {len(data)} bytes, more than the limit of {max_bytes}"
        )
    try:
        doc = json.loads(data, parse_constant=_refuse_constant)
    except UnicodeDecodeError as exc:
        raise BundleError("", f"not UTF-8 text: {exc}") from None
    except json.JSONDecodeError as exc:
        raise BundleError(
            "", f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    return parse_bundle(doc)


def _gunzip_limited(data: bytes, max_bytes: int | None) -> bytes:
    # Decompress incrementally so a gzip bomb is refused before it fills memory.
    d = zlib.decompressobj(wbits=31)
    out = io.BytesIO()
    chunk = 1 << 20
    try:
        buf = d.decompress(data, chunk)
        while True:
            out.write(buf)
            if max_bytes is not None and out.tell() > max_bytes:
                raise BundleTooLargeError(
                    "", f"decompressed bundle exceeds the limit of {max_bytes} bytes"
                )
            if not d.unconsumed_tail:
                break
            buf = d.decompress(d.unconsumed_tail, chunk)
        out.write(d.flush())
    except zlib.error as exc:
        raise BundleError("", f"corrupt gzip data: {exc}") from None
    return out.getvalue()


def read_bundle(path: str | Path, *, max_bytes: int | None = None) -> Demonstration:
    """Read a ``.json`` or ``.json.gz`` bundle file."""
    path = Path(path)
    if max_bytes is not None and path.stat().st_size > max_bytes:
        raise BundleTooLargeError(
            "", f"{path} is {path.stat().st_size} bytes, more than the limit of {max_bytes}"
        )
    return decode_bundle_bytes(path.read_bytes(), max_bytes=max_bytes)


def _stream_to_dict(stream: JointStream) -> dict[str, Any]:
    frames: list[Any] = []
    for row, lost in zip(stream.frames.tolist(), stream.lost.tolist(), strict=True):
        frames.append(None if lost else [None if v != v else v for v in row])
    return {"t0": stream.t0, "rate_hz": stream.rate_hz, "frames": frames}


def _phrase_to_dict(p: Phrase) -> dict[str, Any]:
    d: dict[str, Any] = {"start": p.start, "end": p.end, "text": p.text}
    if p.confidence is not None:
        d["confidence"] = p.confidence
    return d


def _event_to_dict(e: Event) -> dict[str, Any]:
    d: dict[str, Any] = {"t": e.t, "type": e.type}
    if e.has_value:
        d["value"] = e.value
    d.update(e.extra)
    return d


def bundle_to_dict(demo: Demonstration, *, include_annotations: bool = True) -> dict[str, Any]:
    s = demo.session
    session: dict[str, Any] = {"id": s.id, "participant": s.participant, "wizard": s.wizard}
    if s.recorded_at is not None:
        session["recorded_at"] = s.recorded_at
    session["notes"] = s.notes
    session.update(s.extra)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "session": session,
        "joint_channels": list(JOINT_CHANNELS),
        "robot_joints": _stream_to_dict(demo.robot_joints),
        "child_joints": _stream_to_dict(demo.child_joints),
        "robot_phrases": [_phrase_to_dict(p) for p in demo.robot_phrases],
        "child_phrases": [_phrase_to_dict(p) for p in demo.child_phrases],
        "events": [_event_to_dict(e) for e in demo.events],
    }
    if include_annotations and demo.annotations is not None:
        doc["annotations"] = demo.annotations
    return doc


def encode_bundle(demo: Demonstration, *, gzip_level: int | None = None) -> bytes:
    data = json.dumps(bundle_to_dict(demo), separators=(",", ":"), allow_nan=False).encode()
    return gzip.compress(data, compresslevel=gzip_level) if gzip_level else data


def write_bundle(demo: Demonstration, path: str | Path) -> Path:
    """Write a bundle; ``.gz`` in the name selects gzip."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_bundle(demo, gzip_level=6 if path.suffix == ".gz" else None))
    return path
