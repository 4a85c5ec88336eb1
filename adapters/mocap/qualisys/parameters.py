"""QTM RT parameters XML (``GetParameters General 6D Skeleton``): read and write the parts a
skeleton stream needs — the frame rate, the 6DOF body names (their order is the order of the
bodies in every 6D component) and the skeletons' segment trees.

Skeletons use the hierarchical layout of protocol 1.21 and later: ``Skeletons/Skeleton
@Name/Segments/Segment @Name @ID`` with child ``Segment`` elements nested inside their parent,
each with a ``DefaultTransform`` (rest position in mm and rotation relative to the parent).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from mocapbench.motion import Skeleton

from .codec import QtmDecodeError

MM_PER_M = 1000.0


class QtmParametersError(QtmDecodeError):
    """A parameters XML document that cannot be read or does not describe a skeleton."""


@dataclass(frozen=True)
class SegmentDefinition:
    name: str
    id: int
    parent_id: int | None
    position_mm: tuple[float, float, float]  # rest position in the parent's frame
    rotation: tuple[float, float, float, float]  # rest rotation, scalar-last


@dataclass(frozen=True)
class SkeletonDefinition:
    """A skeleton as QTM describes it; segments are listed parents first."""

    name: str
    segments: tuple[SegmentDefinition, ...]
    scale: float = 1.0

    def to_skeleton(self) -> Skeleton:
        """The canonical Skeleton (metres; segment order as in the XML)."""
        index_of_id: dict[int, str] = {}
        edges = []
        for segment in self.segments:
            parent = None if segment.parent_id is None else index_of_id[segment.parent_id]
            edges.append((segment.name, parent, np.array(segment.position_mm) / MM_PER_M))
            index_of_id[segment.id] = segment.name
        return Skeleton.from_edges(edges)

    def in_lab_frame(self) -> SkeletonDefinition:
        """The rest transforms in lab coordinates (``GetParameters Skeleton:global``); only
        for rest poses without rotations, as :meth:`from_skeleton` makes them."""
        if any(s.rotation != (0.0, 0.0, 0.0, 1.0) for s in self.segments):
            raise QtmParametersError("lab-frame rest transforms need identity rest rotations")
        lab: dict[int, np.ndarray] = {}
        segments = []
        for segment in self.segments:
            here = np.array(segment.position_mm)
            if segment.parent_id is not None:
                here = here + lab[segment.parent_id]
            lab[segment.id] = here
            segments.append(
                SegmentDefinition(
                    segment.name,
                    segment.id,
                    segment.parent_id,
                    (float(here[0]), float(here[1]), float(here[2])),
                    segment.rotation,
                )
            )
        return SkeletonDefinition(self.name, tuple(segments), self.scale)

    @classmethod
    def from_skeleton(cls, name: str, skeleton: Skeleton) -> SkeletonDefinition:
        """Segment ids 1, 2, ... in joint order, rest offsets in mm, identity rest rotations."""
        segments = tuple(
            SegmentDefinition(
                joint,
                index + 1,
                None if parent < 0 else parent + 1,
                tuple(float(v) * MM_PER_M for v in skeleton.offsets[index]),  # type: ignore[arg-type]
                (0.0, 0.0, 0.0, 1.0),
            )
            for index, (joint, parent) in enumerate(
                zip(skeleton.names, skeleton.parents, strict=True)
            )
        )
        return cls(name, segments)


@dataclass(frozen=True)
class QtmParameters:
    frequency_hz: float | None
    body_names: tuple[str, ...]
    skeletons: tuple[SkeletonDefinition, ...]

    def skeleton(self, name: str | None = None) -> SkeletonDefinition:
        """The skeleton called ``name`` (the first one when None)."""
        if not self.skeletons:
            raise QtmParametersError("QTM describes no skeleton (define one in the QTM project)")
        if name is None:
            return self.skeletons[0]
        for skeleton in self.skeletons:
            if skeleton.name == name:
                return skeleton
        known = ", ".join(repr(s.name) for s in self.skeletons)
        raise QtmParametersError(f"QTM has no skeleton {name!r}; it has {known}")


# -- reading ------------------------------------------------------------------------------


def _float(element: ET.Element, attribute: str, where: str) -> float:
    text = element.get(attribute)
    try:
        return float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise QtmParametersError(
            f"{where}: attribute {attribute}={text!r} is not a number"
        ) from None


def _transform(segment: ET.Element, where: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    transform = segment.find("DefaultTransform")
    if transform is None:
        transform = segment.find("Transform")
    position = None if transform is None else transform.find("Position")
    rotation = None if transform is None else transform.find("Rotation")
    xyz = (0.0, 0.0, 0.0)
    quat = (0.0, 0.0, 0.0, 1.0)
    if position is not None:
        xyz = tuple(_float(position, axis, where) for axis in "XYZ")  # type: ignore[assignment]
    if rotation is not None:
        quat = tuple(_float(rotation, axis, where) for axis in "XYZW")  # type: ignore[assignment]
    return xyz, quat


def _segments(
    element: ET.Element, parent_id: int | None, skeleton: str
) -> Iterator[SegmentDefinition]:
    name = element.get("Name")
    where = f"skeleton {skeleton!r} segment {name!r}"
    if not name:
        raise QtmParametersError(f"skeleton {skeleton!r}: a segment has no Name")
    try:
        segment_id = int(element.get("ID", ""))
    except ValueError:
        raise QtmParametersError(f"{where}: ID {element.get('ID')!r} is not an integer") from None
    position, rotation = _transform(element, where)
    yield SegmentDefinition(name, segment_id, parent_id, position, rotation)  # type: ignore[arg-type]
    for child in element.findall("Segment"):
        yield from _segments(child, segment_id, skeleton)


def _skeleton(element: ET.Element) -> SkeletonDefinition:
    name = element.get("Name") or ""
    roots = element.findall("Segments/Segment")
    if len(roots) != 1:
        raise QtmParametersError(f"skeleton {name!r} has {len(roots)} root segments, expected 1")
    segments = tuple(_segments(roots[0], None, name))
    if len({s.id for s in segments}) != len(segments):
        raise QtmParametersError(f"skeleton {name!r}: duplicate segment IDs")
    if len({s.name for s in segments}) != len(segments):
        raise QtmParametersError(f"skeleton {name!r}: duplicate segment names")
    scale_text = element.findtext("Scale")
    try:
        scale = 1.0 if scale_text is None else float(scale_text)
    except ValueError:
        raise QtmParametersError(f"skeleton {name!r}: Scale {scale_text!r}") from None
    return SkeletonDefinition(name, segments, scale)


def parse_parameters(xml: str) -> QtmParameters:
    """The frame rate, 6DOF body names and skeletons of a parameters document."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise QtmParametersError(f"parameters are not XML: {exc}") from None
    frequency_text = root.findtext("General/Frequency")
    try:
        frequency = None if frequency_text is None else float(frequency_text)
    except ValueError:
        raise QtmParametersError(f"General/Frequency {frequency_text!r} is not a number") from None
    bodies = tuple(
        (name or "").strip() for name in (b.findtext("Name") for b in root.iterfind("The_6D/Body"))
    )
    skeletons = tuple(_skeleton(s) for s in root.iterfind("Skeletons/Skeleton"))
    return QtmParameters(frequency, bodies, skeletons)


# -- writing (the emulator) ---------------------------------------------------------------


def _xyz(parent: ET.Element, tag: str, values: Sequence[float], axes: str = "XYZ") -> None:
    ET.SubElement(parent, tag, {a: f"{v:.6f}" for a, v in zip(axes, values, strict=True)})


def _segment_element(
    parent: ET.Element,
    segment: SegmentDefinition,
    children: dict[int | None, list[SegmentDefinition]],
) -> None:
    element = ET.SubElement(parent, "Segment", {"Name": segment.name, "ID": str(segment.id)})
    ET.SubElement(element, "Solver").text = "Global Optimization"
    for tag in ("Transform", "DefaultTransform"):
        transform = ET.SubElement(element, tag)
        _xyz(transform, "Position", segment.position_mm)
        _xyz(transform, "Rotation", segment.rotation, "XYZW")
    ET.SubElement(element, "DegreesOfFreedom")
    _xyz(element, "Endpoint", (0.0, 0.0, 0.0))
    ET.SubElement(element, "Markers")
    ET.SubElement(element, "RigidBodies")
    for child in children.get(segment.id, []):
        _segment_element(element, child, children)


def parameters_xml(
    *,
    version: str = "1.25",
    frequency_hz: float | None = None,
    body_names: Sequence[str] = (),
    skeletons: Sequence[SkeletonDefinition] = (),
    sections: Sequence[str] = ("general", "6d", "skeleton"),
) -> str:
    """A ``GetParameters`` answer with the requested ``sections`` (lower-case names)."""
    root = ET.Element(f"QTM_Parameters_Ver_{version}")
    if "general" in sections and frequency_hz is not None:
        general = ET.SubElement(root, "General")
        ET.SubElement(general, "Frequency").text = f"{frequency_hz:g}"
    if "6d" in sections:
        six_d = ET.SubElement(root, "The_6D")
        for name in body_names:
            body = ET.SubElement(six_d, "Body")
            ET.SubElement(body, "Name").text = name
            ET.SubElement(body, "Enabled").text = "true"
            ET.SubElement(body, "Color", {"R": "0", "G": "255", "B": "0"})
    if "skeleton" in sections:
        skeletons_element = ET.SubElement(root, "Skeletons")
        for skeleton in skeletons:
            element = ET.SubElement(skeletons_element, "Skeleton", {"Name": skeleton.name})
            ET.SubElement(element, "Solver").text = "Global Optimization"
            ET.SubElement(element, "Scale").text = f"{skeleton.scale:.6f}"
            segments = ET.SubElement(element, "Segments")
            children: dict[int | None, list[SegmentDefinition]] = {}
            for segment in skeleton.segments:
                children.setdefault(segment.parent_id, []).append(segment)
            for root_segment in children.get(None, []):
                _segment_element(segments, root_segment, children)
    return ET.tostring(root, encoding="unicode")
