"""NatNet datagrams as JSON-ready objects, values as on the wire (``mocapbench decode``).

:class:`WireDecoder` is stateful like a real client: a server-info message sets the bitstream
version and the clock frequency that later frames need (for layout and for latencies). When a
frame arrives before any server info, the version is inferred from the frame's own size and
the object says so (``"bitstream_inferred": true``).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections import Counter
from typing import Any

from . import codec
from .codec import (
    Bare,
    EchoRequest,
    EchoResponse,
    FrameOfData,
    MessageId,
    MessageString,
    ModelDefinitions,
    NatNetError,
    Records,
    Request,
    Response,
    SenderInfo,
    ServerInfo,
    UnknownMessage,
    Version,
)

_MESSAGE_NAMES = {m.value: m.name.lower() for m in MessageId}
_MESSAGE_NAMES.update(
    {
        MessageId.SERVERINFO: "server_info",
        MessageId.MODELDEF: "model_def",
        MessageId.FRAMEOFDATA: "frame_of_data",
        MessageId.MESSAGESTRING: "message_string",
        MessageId.ECHOREQUEST: "echo_request",
        MessageId.ECHORESPONSE: "echo_response",
        MessageId.DISCONNECTBYTIMEOUT: "disconnect_by_timeout",
    }
)
_MODELDEF_GUESSES = (Version(4, 1), Version(4, 0), Version(3, 0), Version(2, 10))


def message_type_name(message_id: int) -> str:
    return _MESSAGE_NAMES.get(message_id, f"unknown_{message_id}")


class WireDecoder:
    """Decode a sequence of NatNet UDP payloads (each starting at the 4-byte header)."""

    def __init__(self, version: Version | str | None = None) -> None:
        self.version: Version | None = (
            Version.parse(version) if isinstance(version, str) else version
        )
        self.clock_frequency: int | None = None
        self.counts: Counter[str] = Counter()
        self.malformed = 0
        self.frames = 0
        self.gaps = 0
        self.dropped = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.skipped_bytes = 0
        self._last_frame: int | None = None
        self._decoded_with: Version | None = None

    def feed(self, payload: bytes) -> list[dict[str, Any]]:
        """One datagram -> its decoded objects. Raises :class:`NatNetError` when malformed."""
        try:
            message_id, body = codec.split_header(payload)
            version, inferred = self._version_for(message_id, body)
            message = codec.decode(payload, version)
            self._decoded_with = version
        except NatNetError:
            self.malformed += 1
            raise
        self.counts[message_type_name(message_id)] += 1
        obj = self._to_json(message)
        if inferred:
            obj["bitstream_inferred"] = True
        return [obj]

    def summary(self) -> dict[str, Any]:
        return {
            "messages": dict(sorted(self.counts.items())),
            "malformed": self.malformed,
            "frames": self.frames,
            "gaps": self.gaps,
            "dropped": self.dropped,
            "duplicates": self.duplicates,
            "out_of_order": self.out_of_order,
            "skipped_bytes": self.skipped_bytes,
            "bitstream": None if self.version is None else str(self.version),
            "clock_frequency": self.clock_frequency,
        }

    # -- internals ----------------------------------------------------------------------------
    def _version_for(self, message_id: int, body: bytes) -> tuple[Version | None, bool]:
        if self.version is not None or message_id not in (
            MessageId.FRAMEOFDATA,
            MessageId.MODELDEF,
        ):
            return self.version, False
        if message_id == MessageId.FRAMEOFDATA:
            return codec.infer_frame_version(body), True
        for guess in _MODELDEF_GUESSES:
            try:
                codec.decode_model_definitions(body, guess)
            except NatNetError:
                continue
            return guess, True
        raise NatNetError("no NatNet bitstream version fits these model definitions")

    def _observe_frame_number(self, number: int) -> None:
        last = self._last_frame
        if last is not None and number == last:
            self.duplicates += 1
            return
        if last is not None and number < last:
            self.out_of_order += 1
            return
        if last is not None and number > last + 1:
            self.gaps += 1
            self.dropped += number - last - 1
        self._last_frame = number

    def _to_json(self, message: codec.Message) -> dict[str, Any]:
        if isinstance(message, FrameOfData):
            self.frames += 1
            self.skipped_bytes += message.skipped_bytes
            self._observe_frame_number(message.frame_number)
            return frame_to_json(message, self.clock_frequency, self._decoded_with)
        if isinstance(message, ServerInfo):
            self.version = message.natnet_version
            if message.clock_frequency:
                self.clock_frequency = message.clock_frequency
            return {"type": "server_info", **_plain(message)}
        if isinstance(message, ModelDefinitions):
            return {
                "type": "model_def",
                "datasets": [_description(d) for d in message.descriptions],
            }
        if isinstance(message, SenderInfo):
            return {
                "type": message_type_name(message.message_id),
                "name": message.name,
                "app_version": ".".join(map(str, message.app_version)),
                "natnet_version": ".".join(map(str, message.natnet_version)),
            }
        if isinstance(message, Response):
            return {"type": "response", **_response_values(message, self)}
        if isinstance(message, Request):
            return {"type": "request", "command": message.command}
        if isinstance(message, MessageString):
            return {"type": "message_string", "text": message.text}
        if isinstance(message, EchoRequest | EchoResponse):
            return {"type": message_type_name(message.message_id), **_plain(message)}
        if isinstance(message, Bare):
            return {"type": message_type_name(message.message_id)}
        assert isinstance(message, UnknownMessage)
        return {"type": "unknown", "message_id": message.message_id, "size": len(message.payload)}


def _response_values(message: Response, decoder: WireDecoder) -> dict[str, Any]:
    if message.is_number:  # the meaning (return code or float) depends on the request
        return {"int32": message.as_int(), "float32": message.as_float()}
    text = message.text
    if text.startswith("Bitstream,"):  # the server confirms a changed bitstream version
        with contextlib.suppress(NatNetError):
            decoder.version = Version.parse(text.split(",", 1)[1])
    return {"text": text}


def _plain(obj: Any) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, Version):
            value = str(value)
        elif f.name == "app_version":
            value = ".".join(map(str, value))
        out[f.name] = value
    out.pop("message_id", None)
    return out


def _description(desc: codec.Description) -> dict[str, Any]:
    kind = codec.DatasetType(desc.dataset_type).name.lower() if desc.dataset_type < 7 else "unknown"
    if isinstance(desc, codec.UnknownDescription):
        return {"kind": "unknown", "dataset_type": desc.dataset_type, "size": len(desc.payload)}
    return {"kind": kind, **dataclasses.asdict(desc)}


def _bodies(
    records: Records, layout: codec.FrameLayout, bones: bool = False
) -> list[dict[str, Any]]:
    ids = records["id"].tolist()
    positions = records["position"].tolist()
    rotations = records["rotation"].tolist()
    errors = records["mean_error"].tolist()
    params = records["params"].tolist()
    out = []
    for i, rb_id in enumerate(ids):
        body: dict[str, Any] = {
            "id": rb_id,
            "position": positions[i],
            "rotation": rotations[i],
            "mean_error": errors[i],
            "tracking_valid": bool(params[i] & codec.TRACKING_VALID)
            if layout.rigid_body_params
            else None,
        }
        if bones:
            body["bone_id"] = rb_id & 0xFFFF
        out.append(body)
    return out


def _markers(records: Records) -> list[dict[str, Any]]:
    names = records.dtype.names or ()
    ids = records["id"].tolist()
    positions = records["position"].tolist()
    sizes = records["size"].tolist()
    params = records["params"].tolist() if "params" in names else [None] * len(ids)
    residuals = records["residual"].tolist() if "residual" in names else [None] * len(ids)
    out = []
    for i, packed in enumerate(ids):
        p = params[i]
        out.append(
            {
                "model_id": (packed >> 16) & 0xFFFF,
                "marker_id": packed & 0xFFFF,
                "position": positions[i],
                "size": sizes[i],
                "params": p,
                "occluded": None if p is None else bool(p & codec.OCCLUDED),
                "point_cloud_solved": None if p is None else bool(p & codec.POINT_CLOUD_SOLVED),
                "model_solved": None if p is None else bool(p & codec.MODEL_SOLVED),
                "has_model": None if p is None else bool(p & codec.HAS_MODEL),
                "unlabeled": None if p is None else bool(p & codec.UNLABELED),
                "active": None if p is None else bool(p & codec.ACTIVE),
                "residual": residuals[i],
            }
        )
    return out


def frame_to_json(
    frame: FrameOfData, clock_frequency: int | None = None, version: Version | None = None
) -> dict[str, Any]:
    """A frame as a JSON-ready dict (keys as issue 4 lists them), values as on the wire."""
    layout = codec.frame_layout(version or _frame_version(frame))
    obj: dict[str, Any] = {
        "type": "frame_of_data",
        "frame": frame.frame_number,
        "timestamp": frame.timestamp,
        "marker_sets": [
            {"name": ms.name, "markers": ms.positions.tolist()} for ms in frame.marker_sets
        ],
        "unlabeled_markers": frame.unlabeled_markers.tolist(),
        "rigid_bodies": _bodies(frame.rigid_bodies, layout),
        "skeletons": [
            {"id": s.id, "bones": _bodies(s.bones, layout, bones=True)} for s in frame.skeletons
        ],
        "assets": [
            {
                "id": a.id,
                "rigid_bodies": _bodies(a.rigid_bodies, layout),
                "markers": _markers(a.markers),
            }
            for a in frame.assets
        ],
        "labeled_markers": _markers(frame.labeled_markers),
        "force_plates": [
            {"id": p.id, "channels": [c.tolist() for c in p.channels]} for p in frame.force_plates
        ],
        "devices": [
            {"id": d.id, "channels": [c.tolist() for c in d.channels]} for d in frame.devices
        ],
        "timecode": frame.timecode,
        "timecode_subframe": frame.timecode_subframe,
        "camera_mid_exposure": frame.camera_mid_exposure,
        "camera_data_received": frame.camera_data_received,
        "transmit_timestamp": frame.transmit_timestamp,
        "precision_timestamp_seconds": frame.precision_timestamp_seconds,
        "precision_timestamp_fraction": frame.precision_timestamp_fraction,
        "params": frame.params,
        "is_recording": frame.is_recording,
        "tracked_models_changed": frame.tracked_models_changed,
    }
    transmit = frame.transmit_timestamp
    if clock_frequency and transmit is not None:
        # as Motive's sample client reports them
        received, exposure = frame.camera_data_received or 0, frame.camera_mid_exposure or 0
        obj["software_latency_ms"] = (transmit - received) * 1000.0 / clock_frequency
        obj["system_latency_ms"] = (transmit - exposure) * 1000.0 / clock_frequency
    return obj


def _frame_version(frame: FrameOfData) -> Version:
    """The oldest layout consistent with what a decoded frame holds (for flag meanings)."""
    if frame.rigid_body_markers is not None:
        return Version(2, 10)
    if frame.precision_timestamp_seconds is not None:
        return Version(4, 0)
    return Version(3, 0)
