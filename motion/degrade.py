"""Degradation profiles: what a capture system and its processing do to a perfect motion.

A profile is a set of documented parameters; ``ideal`` has none. They are applied in the order
a real chain applies them: measurement noise, the system's low-pass filter, occlusion gaps
(optionally gap-filled), quaternion sign flips, and frames lost on the way. The numbers of the
system profiles are plausible magnitudes for each kind of system, not measurements of any
product (README "Synthetic walker" has the table and the reasoning).

The degradations draw from their own random stream (derived from the seed), so the same seed
gives the same underlying walk under every profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from .skeleton import Skeleton
from .skeletons import WalkerError
from .take import Take

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class DegradationProfile:
    """How one kind of capture system degrades motion (every parameter 0 = off)."""

    name: str
    rate_hz: float = 120.0  # the system's frame rate in the paper's comparison (CLI default)
    position_jitter_mm: float = 0.0  # RMS noise on the root translation, per axis
    rotation_jitter_deg: float = 0.0  # RMS angle of a random rotation applied to each joint
    jitter_correlation_s: float = 0.0  # 0: white noise; else AR(1) noise with this time constant
    lowpass_hz: float = 0.0  # 2nd-order Butterworth cut-off (zero-lag on takes, causal live)
    occlusion_rate_hz: float = 0.0  # gaps started per joint and second
    occlusion_mean_s: float = 0.0  # mean gap length (exponentially distributed)
    gap_fill: str = "none"  # "none": NaN in the take; "linear": lerp/slerp across the gap
    sign_flip_rate_hz: float = 0.0  # per joint and second: the quaternion's sign flips
    sign_flip_mean_s: float = 0.5  # how long a flipped sign lasts on average
    drop_rate: float = 0.0  # probability that a frame never arrives
    description: str = ""

    def __post_init__(self) -> None:
        if self.gap_fill not in ("none", "linear"):
            raise WalkerError(f"gap_fill must be 'none' or 'linear', got {self.gap_fill!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and (not math.isfinite(value) or value < 0):
                raise WalkerError(f"profile parameter {f.name} must be >= 0, got {value}")
        if self.drop_rate >= 1:
            raise WalkerError("drop_rate must be below 1")
        if self.occlusion_rate_hz > 0 and self.occlusion_mean_s <= 0:
            raise WalkerError("occlusion_mean_s must be positive when occlusions are on")

    @property
    def is_ideal(self) -> bool:
        return all(
            getattr(self, f.name) in (0.0, "none")
            for f in fields(self)
            if f.name not in ("name", "rate_hz", "description", "sign_flip_mean_s")
        )

    def with_changes(self, **changes: Any) -> DegradationProfile:
        return replace(self, **changes)


# Frame rates as in the brief for the paper's four systems (A.R.T. 250 Hz, Vicon 150 Hz,
# OptiTrack 120 Hz, The Captury 50 Hz); see README for what is and is not verified.
_PROFILES = {
    "ideal": DegradationProfile("ideal", 120.0, description="no degradation at all"),
    "art": DegradationProfile(
        "art",
        250.0,
        position_jitter_mm=0.1,
        rotation_jitter_deg=0.07,
        lowpass_hz=12.0,
        occlusion_rate_hz=0.003,
        occlusion_mean_s=0.08,
        gap_fill="linear",
        drop_rate=0.0005,
        description="active-marker optical tracking with a body model: least noise, rare gaps",
    ),
    "vicon": DegradationProfile(
        "vicon",
        150.0,
        position_jitter_mm=0.3,
        rotation_jitter_deg=0.25,
        lowpass_hz=10.0,
        occlusion_rate_hz=0.006,
        occlusion_mean_s=0.1,
        gap_fill="linear",
        description="passive-marker optical, post-processed: low noise, gaps filled",
    ),
    "optitrack": DegradationProfile(
        "optitrack",
        120.0,
        position_jitter_mm=0.5,
        rotation_jitter_deg=0.4,
        lowpass_hz=10.0,
        occlusion_rate_hz=0.012,
        occlusion_mean_s=0.12,
        gap_fill="linear",
        sign_flip_rate_hz=0.02,
        drop_rate=0.002,
        description="passive-marker optical, fewer cameras: more noise and gaps, sign flips",
    ),
    "captury": DegradationProfile(
        "captury",
        50.0,
        position_jitter_mm=3.0,
        rotation_jitter_deg=1.5,
        jitter_correlation_s=0.1,
        lowpass_hz=6.0,
        drop_rate=0.005,
        description="markerless video: slow, correlated pose error, filtered, no gaps",
    ),
}


def degradation_profile(name: str) -> DegradationProfile:
    """The profile called ``name`` (see :func:`profile_names`)."""
    key = name.lower()
    if key not in _PROFILES:
        raise WalkerError(f"unknown profile {name!r}; choose one of {', '.join(_PROFILES)}")
    return _PROFILES[key]


def profile_names() -> list[str]:
    return list(_PROFILES)


# -- application ---------------------------------------------------------------------------


class _PoseLike(Protocol):
    time: FloatArray
    root_position: FloatArray
    rotation: FloatArray
    local_translation: FloatArray | None


@dataclass
class Chunk:
    """A run of degraded live frames."""

    time: FloatArray
    frame: IntArray
    root_position: FloatArray
    rotation: FloatArray
    local_translation: FloatArray | None
    valid: BoolArray


class Degrader:
    """Applies a profile to a whole take, or chunk by chunk to a live stream (keeping state)."""

    def __init__(
        self,
        profile: DegradationProfile,
        skeleton: Skeleton,
        rate_hz: float,
        seed: int,
        *,
        pelvis_index: int = 0,
        fixed_joints: tuple[int, ...] = (),
    ) -> None:
        self.profile = profile
        self.pelvis_index = pelvis_index
        # joints without a rotation of their own (a floor-level root, end-effector joints):
        # a tracker measures nothing there, so they get no noise and no gaps of their own
        self.fixed = np.zeros(skeleton.n_joints, dtype=bool)
        self.fixed[list(fixed_joints)] = True
        self.skeleton = skeleton
        self.dt = 1.0 / rate_hz
        self.rng = np.random.default_rng([seed, 0x5EED])
        n = skeleton.n_joints
        self._descendants = _descendant_masks(skeleton)
        # live state
        self._noise_rot = np.zeros((n, 3))
        self._noise_pos = np.zeros(3)
        self._gap_left = np.zeros(n)
        self._flip_left = np.zeros(n)
        self._held: tuple[FloatArray, FloatArray, FloatArray | None] | None = None
        self._filter_state: dict[str, FloatArray] = {}
        self._last_rotation: FloatArray | None = None

    # -- shared pieces ---------------------------------------------------------------------
    def _ar_coefficient(self) -> float:
        tau = self.profile.jitter_correlation_s
        return 0.0 if tau <= 0 else math.exp(-self.dt / tau)

    def _noise(
        self, count: int, shape: tuple[int, ...], state: FloatArray, rms: float
    ) -> FloatArray:
        """``count`` samples of AR(1) (or white) noise with per-component RMS ``rms``."""
        a = self._ar_coefficient()
        innovations = self.rng.normal(0.0, rms * math.sqrt(1 - a * a), size=(count, *shape))
        if a == 0.0:
            return innovations
        out = np.empty_like(innovations)
        current = state.copy()
        for i in range(count):
            current = a * current + innovations[i]
            out[i] = current
        state[...] = current
        return out

    def _jitter(
        self, root: FloatArray, rotation: FloatArray, translation: FloatArray | None
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        p = self.profile
        count, n_joints = rotation.shape[:2]
        if p.position_jitter_mm > 0:
            noise = self._noise(count, (3,), self._noise_pos, p.position_jitter_mm / 1000.0)
            if translation is not None:  # the pelvis hangs under a fixed ground root
                translation = translation.copy()
                translation[:, self.pelvis_index] += noise
            else:
                root = root + noise
        if p.rotation_jitter_deg > 0:
            rms = math.radians(p.rotation_jitter_deg) / math.sqrt(3)
            vec = self._noise(count, (n_joints, 3), self._noise_rot, rms)
            vec[:, self.fixed] = 0.0
            from scipy.spatial.transform import Rotation

            flat = Rotation.from_quat(rotation.reshape(-1, 4)) * Rotation.from_rotvec(
                vec.reshape(-1, 3)
            )
            rotation = flat.as_quat().reshape(count, n_joints, 4)
            rotation[rotation[..., 3] < 0] *= -1.0
        return root, rotation, translation

    def _filter(self, data: FloatArray, key: str, live: bool) -> FloatArray:
        # scipy.signal costs about a second to import: only profiles that smooth pay for it
        from scipy.signal import butter, filtfilt, lfilter, lfilter_zi

        p = self.profile
        nyquist = 0.5 / self.dt
        if p.lowpass_hz <= 0 or p.lowpass_hz >= nyquist:
            return data
        b, a = butter(2, p.lowpass_hz / nyquist)
        flat = data.reshape(len(data), -1)
        if not live:
            if len(flat) <= 3 * max(len(a), len(b)):
                return data
            return np.asarray(filtfilt(b, a, flat, axis=0)).reshape(data.shape)
        if key not in self._filter_state:
            self._filter_state[key] = lfilter_zi(b, a)[:, None] * flat[0][None, :]
        out, self._filter_state[key] = lfilter(b, a, flat, axis=0, zi=self._filter_state[key])
        return np.asarray(out).reshape(data.shape)

    def _smooth(
        self,
        root: FloatArray,
        rotation: FloatArray,
        translation: FloatArray | None,
        live: bool,
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        if self.profile.lowpass_hz <= 0:
            return root, rotation, translation
        root = self._filter(root, "root", live)
        quat = self._filter(rotation, "rotation", live)
        quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
        if translation is not None:
            translation = self._filter(translation, "translation", live)
        return root, quat, translation

    def _occlusion_mask(self, count: int, live: bool) -> BoolArray:
        """True where a joint is hidden (the root is never hidden: a body model keeps it)."""
        p = self.profile
        n = self.skeleton.n_joints
        hidden = np.zeros((count, n), dtype=bool)
        if p.occlusion_rate_hz <= 0:
            return hidden
        starts = self.rng.random((count, n)) < p.occlusion_rate_hz * self.dt
        lengths = self.rng.exponential(p.occlusion_mean_s, size=(count, n))
        left = self._gap_left if live else np.zeros(n)
        for i in range(count):
            left = np.where(starts[i] & (left <= 0), lengths[i], left)
            hidden[i] = left > 0
            left = left - self.dt
        if live:
            self._gap_left = left
        hidden[:, 0] = False
        hidden[:, self.fixed] = False
        # a hidden joint hides the global pose of everything hanging from it
        return (hidden.astype(np.int64) @ self._descendants.astype(np.int64)) > 0

    def _sign_flips(self, rotation: FloatArray, live: bool) -> FloatArray:
        p = self.profile
        if p.sign_flip_rate_hz <= 0:
            return rotation
        count, n = rotation.shape[:2]
        starts = self.rng.random((count, n)) < p.sign_flip_rate_hz * self.dt
        lengths = self.rng.exponential(p.sign_flip_mean_s, size=(count, n))
        left = self._flip_left if live else np.zeros(n)
        flipped = np.zeros((count, n), dtype=bool)
        for i in range(count):
            left = np.where(starts[i] & (left <= 0), lengths[i], left)
            flipped[i] = left > 0
            left = left - self.dt
        if live:
            self._flip_left = left
        out = rotation.copy()
        out[flipped] *= -1.0
        return out

    def _kept_frames(self, count: int) -> BoolArray:
        if self.profile.drop_rate <= 0:
            return np.ones(count, dtype=bool)
        return self.rng.random(count) >= self.profile.drop_rate

    # -- whole takes -----------------------------------------------------------------------
    def take(self, take: Take) -> Take:
        """``take`` degraded by the profile (the ideal profile returns it unchanged)."""
        if self.profile.is_ideal:
            return take
        root, rotation, translation = self._jitter(
            take.root_position, take.rotation, take.local_translation
        )
        root, rotation, translation = self._smooth(root, rotation, translation, live=False)
        hidden = self._occlusion_mask(take.n_frames, live=False)
        own = self._own_gaps(hidden)
        rotation = rotation.copy()
        rotation[own] = np.nan
        if self.profile.gap_fill == "linear":
            rotation = _fill_rotation_gaps(rotation, take.time)
        rotation = self._sign_flips(rotation, live=False)
        keep = self._kept_frames(take.n_frames)
        extra = dict(take.meta.extra)
        if "belt_speed_kmh" in extra:
            extra["belt_speed_kmh"] = np.asarray(extra["belt_speed_kmh"])[keep]
        meta = replace(take.meta, extra=extra)
        return Take(
            skeleton=take.skeleton,
            time=take.time[keep],
            frame=take.frame[keep],
            root_position=root[keep],
            rotation=rotation[keep],
            valid=(take.valid & ~hidden)[keep],
            meta=meta,
            local_translation=None if translation is None else translation[keep],
        )

    def _own_gaps(self, hidden: BoolArray) -> BoolArray:
        """Where a joint's own rotation is missing: hidden while its parent is not (its
        descendants are hidden through it and keep their local rotations)."""
        parents = np.array(self.skeleton.parents)
        parent_hidden = np.zeros_like(hidden)
        parent_hidden[:, 1:] = hidden[:, parents[1:]]
        return hidden & ~parent_hidden

    # -- live chunks -----------------------------------------------------------------------
    def stream_chunk(self, pose: _PoseLike, frame_numbers: IntArray) -> Chunk:
        """The next run of live frames; gaps hold the last value and are flagged invalid
        (a live stream cannot interpolate into the future)."""
        count = len(pose.time)
        root, rotation, translation = pose.root_position, pose.rotation, pose.local_translation
        valid = np.ones((count, self.skeleton.n_joints), dtype=bool)
        if not self.profile.is_ideal:
            root, rotation, translation = self._jitter(root, rotation, translation)
            root, rotation, translation = self._smooth(root, rotation, translation, live=True)
            hidden = self._occlusion_mask(count, live=True)
            rotation = self._hold(rotation, self._own_gaps(hidden))
            rotation = self._sign_flips(rotation, live=True)
            valid = ~hidden
        keep = self._kept_frames(count)
        return Chunk(
            time=pose.time[keep],
            frame=frame_numbers[keep],
            root_position=root[keep],
            rotation=rotation[keep],
            local_translation=None if translation is None else translation[keep],
            valid=valid[keep],
        )

    def _hold(self, rotation: FloatArray, own: BoolArray) -> FloatArray:
        out = rotation.copy()
        last = self._last_rotation if self._last_rotation is not None else rotation[0]
        for i in range(len(out)):
            out[i, own[i]] = last[own[i]]
            last = out[i]
        self._last_rotation = last.copy()
        return out


def _descendant_masks(skeleton: Skeleton) -> BoolArray:
    """``mask[j, k]`` is True when joint k is j or hangs below j."""
    n = skeleton.n_joints
    mask = np.eye(n, dtype=bool)
    for k in range(n):
        parent = skeleton.parents[k]
        while parent >= 0:
            mask[parent, k] = True
            parent = skeleton.parents[parent]
    return mask


def _fill_rotation_gaps(rotation: FloatArray, time: FloatArray) -> FloatArray:
    """Slerp each joint across its NaN runs (held at the ends of the take)."""
    from scipy.spatial.transform import Rotation, Slerp

    out = rotation.copy()
    for j in range(rotation.shape[1]):
        missing = np.isnan(rotation[:, j, 0])
        if not missing.any() or missing.all():
            continue
        known = np.flatnonzero(~missing)
        slerp = Slerp(time[known], Rotation.from_quat(rotation[known, j]))
        inside = np.clip(time[missing], time[known[0]], time[known[-1]])
        filled = slerp(inside).as_quat()
        filled[filled[:, 3] < 0] *= -1.0
        out[missing, j] = filled
    return out
