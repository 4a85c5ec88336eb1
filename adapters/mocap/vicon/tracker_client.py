"""Vicon Tracker UDP object stream client: the ``vicon-tracker`` source.

Tracker sends rigid objects, not a skeleton, so the client is given one (a walker template
name or a Skeleton) and maps each object to the joint of the same name: a lab that puts one
tracked object per body segment and names it after the segment gets Frames of that
skeleton. Joints without an object in a frame are invalid; objects with names the skeleton
does not have are counted in ``unmatched_objects`` once per name and otherwise ignored.

A frame whose objects span several datagrams is emitted when every object seen so far in the
stream has arrived, or else when a later frame number starts. An object whose pose is all
zeros is taken as occluded (the SDK reports occluded poses as zeros; unverified for Tracker's
UDP stream). Millimetres become metres; Euler XYZ (see :mod:`.tracker`) becomes a
scalar-last quaternion. Tracker's world is Z up, like ours.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.udp_source import UdpMocapSource
from mocapbench.motion import Frame, Skeleton

from .tracker import DEFAULT_PORT, TrackerDecodeError, TrackerPacket, decode

logger = logging.getLogger(__name__)

EULER_ORDER = "XYZ"  # intrinsic, R = Rx·Ry·Rz (the DataStream SDK's EulerXYZ)


class ViconTrackerSource(UdpMocapSource):
    """``async with ViconTrackerSource("udp://0.0.0.0:51001", skeleton="vicon") as src: ...``"""

    name = "vicon-tracker"
    no_take_control = (
        "the Vicon Tracker UDP object stream is output only: start and name the recording of "
        "each stage in Tracker yourself (<session>_<stage>)"
    )
    label = "Vicon Tracker"
    rate_hz: float  # the option: the stream does not carry it

    def __init__(
        self,
        listen: str = f"udp://0.0.0.0:{DEFAULT_PORT}",
        *,
        skeleton: str | Skeleton = "vicon",
        rate_hz: float = 100.0,
        interface: str | None = None,
        queue_size: int = 4096,
    ) -> None:
        super().__init__(listen, interface=interface, queue_size=queue_size)
        if isinstance(skeleton, str):
            from mocapbench.motion.skeletons import skeleton_template

            skeleton = skeleton_template(skeleton)
        self.skeleton = skeleton
        self.rate_hz = rate_hz
        self.skipped_items = 0
        self.unmatched_objects: set[str] = set()
        self._index = {name: j for j, name in enumerate(skeleton.names)}
        self._seen: set[int] = set()  # joints that ever had an object
        self._objects_known = False
        # frame number, positions, Euler angles, valid, arrived (object present), host time
        self._pending: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int] | None = None

    async def _close(self) -> None:
        self._close_socket()
        self._flush()  # a frame still waiting for its last datagram
        self.end_stream()

    def on_datagram(self, data: bytes, host_time_ns: int) -> None:
        try:
            packet = decode(data)
        except TrackerDecodeError as exc:
            self.count_malformed(exc)
            return
        self.skipped_items += packet.skipped_items
        self._merge(packet, host_time_ns)

    def _merge(self, packet: TrackerPacket, host_time_ns: int) -> None:
        if self._pending is not None and packet.frame_number != self._pending[0]:
            self._flush()
            self._objects_known = True  # one whole frame seen: its objects are the full set
        if self._pending is None:
            n = self.skeleton.n_joints if self.skeleton else 0
            self._pending = (
                packet.frame_number,
                np.full((n, 3), np.nan),
                np.full((n, 3), np.nan),
                np.zeros(n, dtype=bool),
                np.zeros(n, dtype=bool),
                host_time_ns,
            )
        _, position, euler, valid, arrived, _ = self._pending
        for obj in packet.objects:
            j = self._index.get(obj.name)
            if j is None:
                if obj.name not in self.unmatched_objects and len(self.unmatched_objects) < 256:
                    self.unmatched_objects.add(obj.name)
                    logger.info("Vicon Tracker: object %r is not a joint; ignored", obj.name)
                continue
            self._seen.add(j)
            arrived[j] = True
            if not any(obj.translation) and not any(obj.rotation):
                continue  # all zeros: occluded
            position[j] = obj.translation
            euler[j] = obj.rotation
            valid[j] = True
        if self._objects_known and all(arrived[j] for j in self._seen):
            self._flush()

    def _flush(self) -> None:
        if self._pending is None:
            return
        frame_number, position, euler, valid, _, host_time_ns = self._pending
        self._pending = None
        orientation = np.full((len(valid), 4), np.nan)
        usable = valid & np.all(np.isfinite(position), axis=1) & np.all(np.isfinite(euler), axis=1)
        if usable.any():
            orientation[usable] = Rotation.from_euler(EULER_ORDER, euler[usable]).as_quat()
        position = np.where(usable[:, None], position / 1000.0, np.nan)
        frame = Frame(
            frame_number, frame_number / self.rate_hz, host_time_ns, position, orientation, usable
        )
        self.deliver(frame)
