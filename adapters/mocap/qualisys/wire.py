"""``mocapbench decode --vendor qualisys``: QTM RT packets (a TCP stream's bytes, or one UDP
datagram each) as JSON-ready objects, values as on the wire (millimetres; 6D rotations as
matrices, skeleton segments as scalar-last quaternions)."""

from __future__ import annotations

from collections import Counter
from typing import Any

from mocapbench.adapters.mocap.source import StreamHealth
from mocapbench.motion.jsonable import to_jsonable

from .codec import (
    Component,
    ComponentType,
    PacketSplitter,
    PacketType,
    QtmDecodeError,
    QtmEvent,
    RawComponent,
    SixDComponent,
    SkeletonComponent,
    decode_data,
    decode_event,
    decode_text,
)

TEXT_TYPES = {PacketType.ERROR, PacketType.COMMAND, PacketType.XML}


def _type_name(value: int, names: type[PacketType] | type[ComponentType] | type[QtmEvent]) -> str:
    try:
        return names(value).name.lower()
    except ValueError:
        return f"unknown_{value}"


def component_json(component: Component) -> dict[str, Any]:
    name = _type_name(int(component.type), ComponentType)
    if isinstance(component, SixDComponent):
        return {
            "component": name,
            "drop_rate": component.drop_rate,
            "out_of_sync_rate": component.out_of_sync_rate,
            "positions": to_jsonable(component.positions),
            "rotations": to_jsonable(component.rotations),
            **(
                {}
                if component.residuals is None
                else {"residuals": to_jsonable(component.residuals)}
            ),
        }
    if isinstance(component, SkeletonComponent):
        return {"component": name, "skeletons": to_jsonable(component.skeletons)}
    assert isinstance(component, RawComponent)
    return {"component": name, "bytes": len(component.payload)}


class WireDecoder:
    """Decodes QTM RT packets and keeps the stream's health numbers. A bad packet header
    loses the framing of a TCP stream: QtmDecodeError names the byte offset."""

    def __init__(self) -> None:
        self._splitter = PacketSplitter()
        self.offset = 0
        self.packets: Counter[str] = Counter()
        self.components: Counter[str] = Counter()
        self.health = StreamHealth()
        self.first_frame: int | None = None
        self.last_frame: int | None = None

    def feed(self, data: bytes) -> list[dict[str, Any]]:
        before = self.offset + self._splitter.pending
        try:
            packets = self._splitter.feed(data)
        except QtmDecodeError as exc:
            at = before + sum(8 + len(p.body) for p in getattr(exc, "packets", []))
            self.offset = before + len(data)
            raise QtmDecodeError(f"packet at byte {at}: {exc}") from None
        out = []
        for packet in packets:
            at = self.offset
            self.offset += 8 + len(packet.body)
            try:
                out.append(self._packet(packet.type, packet.body))
            except QtmDecodeError as exc:
                raise QtmDecodeError(f"packet at byte {at}: {exc}") from None
        return out

    def _packet(self, kind: int, body: bytes) -> dict[str, Any]:
        name = _type_name(kind, PacketType)
        self.packets[name] += 1
        if kind == PacketType.DATA:
            data = decode_data(body)
            if self.first_frame is None:
                self.first_frame = data.frame_number
            if self.health.observe_frame(data.frame_number, 0):
                self.last_frame = data.frame_number
            components = [component_json(c) for c in data.components]
            self.components.update(c["component"] for c in components)
            return {
                "type": name,
                "timestamp_us": data.timestamp_us,
                "frame_number": data.frame_number,
                "components": components,
            }
        if kind in TEXT_TYPES:
            return {"type": name, "text": decode_text(body)}
        if kind == PacketType.EVENT:
            return {"type": name, "event": _type_name(decode_event(body), QtmEvent)}
        return {"type": name, "bytes": len(body)}

    def summary(self) -> dict[str, Any]:
        return {
            "vendor": "qualisys",
            "packets": dict(self.packets),
            "components": dict(self.components),
            "frames": self.health.frames,
            "first_frame": self.first_frame,
            "last_frame": self.last_frame,
            "dropped": self.health.dropped,
            "duplicates": self.health.duplicates,
            "out_of_order": self.health.out_of_order,
            "pending_bytes": self._splitter.pending,
        }
