"""The gait engine behind the synthetic walker: foot placement on a moving belt, a planned
sequence of gait events, and poses solved from foot and pelvis trajectories.

How a pose is made, per frame:

1. Each foot's path comes first. In stance the foot rolls over its heel, lies flat, rolls over
   the ball of the foot (the toe joint) and at last over the tips of the toes, and whichever
   point it rolls over moves backwards with the belt, so the stance foot moves at belt speed by
   construction. In swing, the ankle, foot pitch and toe angle follow quintic curves that join
   the toe-off state to the next heel-strike state with matching velocities, plus a clearance
   lift and a floor guard.
2. The pelvis oscillates with the gait phase (vertical bounce, sway, rotation, obliquity, tilt)
   and is lowered smoothly where a leg would otherwise be too short to reach its foot.
3. Each leg is solved by analytic two-link inverse kinematics (knee bending forward); trunk,
   head and arms follow phase-locked patterns whose amplitudes grow with speed.

Everything random (step timing, foot placement, amplitudes, the slow wandering on the belt)
comes from one seeded generator, drawn in a fixed order, so the same seed gives the same
motion however the frames are requested (one take or chunk by chunk).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation

from ..skeleton import Skeleton
from ..skeletons import SkeletonRoles, Template, WalkerError

FloatArray = NDArray[np.float64]

LEFT, RIGHT = 0, 1

# -- published gait relations --------------------------------------------------------------

#: Walk ratio (step length / cadence, m per step/min), about constant over ordinary walking
#: speeds for a given person (Sekiya, Nagasaki et al. 1996/1997; Sekiya & Nagasaki 1998,
#: Gait & Posture 7:225-227, about 0.0056-0.0065 for young women and men). With
#: v = step length * cadence / 60 it fixes cadence as sqrt(60 v / walk_ratio).
WALK_RATIO = 0.0062
#: Hip-to-ankle leg length of the adults that walk ratio describes (about 1.75 m tall); the
#: walker scales the walk ratio by leg length, so shorter legs take shorter, quicker steps.
REFERENCE_LEG = 0.86


def walk_ratio(leg_length: float) -> float:
    return WALK_RATIO * leg_length / REFERENCE_LEG


def cadence_steps_per_min(speed_ms: float, leg_length: float = REFERENCE_LEG) -> float:
    """Steps per minute at ``speed_ms`` for a subject with hip-to-ankle ``leg_length``."""
    if speed_ms <= 0:
        raise WalkerError(f"walking speed must be positive, got {speed_ms} m/s")
    return math.sqrt(60.0 * speed_ms / walk_ratio(leg_length))


def stance_fraction(speed_ms: float) -> float:
    """Share of the gait cycle a foot is on the belt: about 62-63 % at 4 km/h, 61 % at 6 km/h
    (Perry & Burnfield, Gait Analysis 2010: ~60 % at free speed, falling as speed rises)."""
    return float(np.clip(0.655 - 0.025 * speed_ms, 0.56, 0.66))


# -- geometry taken from a template --------------------------------------------------------


@dataclass(frozen=True)
class Body:
    """The skeleton dimensions the gait model needs."""

    skeleton: Skeleton
    roles: SkeletonRoles
    index: dict[str, int]
    thigh: float
    shank: float
    hip_offset: tuple[FloatArray, FloatArray]  # pelvis frame, left and right
    ankle_height: float
    ball: FloatArray  # toe joint in the foot frame
    heel: FloatArray  # heel contact point in the foot frame
    tip: FloatArray  # toe tip (end site, end-effector joint or a virtual one) in the toe frame
    pelvis_height: float  # standing

    @property
    def hip_height(self) -> float:
        return self.ankle_height + self.thigh + self.shank

    @property
    def leg(self) -> float:
        return self.thigh + self.shank


def body_from(template: Template, skeleton: Skeleton) -> Body:
    """Dimensions of ``skeleton`` (shaped like ``template``), checking its rest pose is upright."""
    roles = template.roles
    index = {n: i for i, n in enumerate(skeleton.names)}
    off = skeleton.offsets
    for side in (roles.left, roles.right):
        for joint in (side.shank, side.foot):
            o = off[index[joint]]
            if np.linalg.norm(o[:2]) > 1e-3 * max(1.0, abs(o[2])) or o[2] >= 0:
                raise WalkerError(
                    f"joint {joint!r} must hang straight below its parent in the rest pose"
                )
    left = roles.left
    thigh = float(-off[index[left.shank], 2])
    shank = float(-off[index[left.foot], 2])
    hip = off[index[left.thigh]]
    ball = off[index[left.toe]].copy()
    template_pelvis = template.skeleton.offsets[template.skeleton.index(roles.pelvis), 2]
    template_leg = -sum(
        template.skeleton.offsets[template.skeleton.index(n), 2] for n in (left.shank, left.foot)
    )
    pelvis_height = float(template_pelvis * (thigh + shank) / template_leg)
    ankle_height = pelvis_height + float(hip[2]) - thigh - shank
    heel = np.array([-0.35 * ball[0], 0.0, -ankle_height])
    tip = _tip_offset(skeleton, index[left.toe])
    if np.linalg.norm(tip) < 1e-6:
        # no toe tip in the skeleton (Bandai's End Sites are empty): the foot still rolls
        # over real toes, so give the contact model a tip just above the floor
        tip = np.array([0.6 * ball[0], 0.0, -(ankle_height + ball[2]) + 0.005])
    mirror = np.array([1.0, -1.0, 1.0])
    right_hip = off[index[roles.right.thigh]]
    if not np.allclose(right_hip * mirror, hip, atol=1e-3):
        raise WalkerError("the walker needs left and right legs that mirror each other")
    return Body(
        skeleton=skeleton,
        roles=roles,
        index=index,
        thigh=thigh,
        shank=shank,
        hip_offset=(hip.copy(), right_hip.copy()),
        ankle_height=ankle_height,
        ball=ball,
        heel=heel,
        tip=tip,
        pelvis_height=pelvis_height,
    )


def _tip_offset(skeleton: Skeleton, toe: int) -> FloatArray:
    for parent, offset in zip(skeleton.end_site_parents, skeleton.end_site_offsets, strict=True):
        if parent == toe:
            return np.array(offset)
    for j, parent in enumerate(skeleton.parents):
        if parent == toe:
            return np.array(skeleton.offsets[j])
    return np.zeros(3)


# -- belt ----------------------------------------------------------------------------------


class BeltTrack:
    """Belt speed and travelled distance on a fixed grid, sampled once and then kept.

    The distance S(t) (metres of belt that passed under the subject) is what a stance foot
    follows: its position is a constant minus S(t). The speed function is sampled on the
    frame grid when a time is first needed, so a live speed source is read once per grid step
    (at most about one step ahead of the frame being produced, because the gait plans the
    next foot placement).
    """

    def __init__(self, speed_ms: Callable[[float], float], dt: float, t0: float) -> None:
        self._speed = speed_ms
        self.dt = dt
        self.t0 = t0
        self._v: list[float] = [self._read(t0)]
        self._s: list[float] = [0.0]
        self._first = 0  # grid index of _v[0] (older samples are forgotten in live use)

    def _read(self, t: float) -> float:
        v = float(self._speed(t))
        if not math.isfinite(v) or v < 0:
            raise WalkerError(f"belt speed must be a non-negative number, got {v}")
        return v

    def _grid(self, n: int) -> FloatArray:
        return self.t0 + (self._first + np.arange(n, dtype=np.float64)) * self.dt

    def forget_before(self, t: float) -> None:
        """Drop samples older than ``t`` (an endless stream must not grow without bound)."""
        drop = math.floor((t - self.t0) / self.dt) - self._first
        drop = min(drop, len(self._v) - 2)
        if drop > 0:
            del self._v[:drop], self._s[:drop]
            self._first += drop

    def _extend(self, t: float) -> None:
        need = math.ceil((t - self.t0) / self.dt) + 2 - self._first
        while len(self._v) < need:
            t_next = self.t0 + (self._first + len(self._v)) * self.dt
            v = self._read(t_next)
            self._s.append(self._s[-1] + 0.5 * (v + self._v[-1]) * self.dt)
            self._v.append(v)

    def sampled_speed(self, t: float) -> float | None:
        """The speed kept for the grid step at ``t``, or None when it was not read yet."""
        index = math.floor((t - self.t0) / self.dt) - self._first
        return self._v[index] if 0 <= index < len(self._v) else None

    def read_now(self, t: float) -> float:
        """The speed source read again for ``t`` (a live belt answers with its speed now)."""
        return self._read(t)

    def resample_after(self, t: float) -> None:
        """Forget the samples after ``t`` (read ahead from a live belt whose speed has changed
        since); they are read again when needed. The distance up to ``t`` stays as it was."""
        keep = math.ceil((t - self.t0) / self.dt) + 2 - self._first
        if 2 <= keep < len(self._v):
            del self._v[keep:], self._s[keep:]

    def distance(self, t: FloatArray | float) -> FloatArray:
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        self._extend(float(t_arr.max()))
        return np.interp(t_arr, self._grid(len(self._s)), np.asarray(self._s))

    def speed(self, t: FloatArray | float) -> FloatArray:
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        self._extend(float(t_arr.max()))
        return np.interp(t_arr, self._grid(len(self._v)), np.asarray(self._v))


# -- the plan ------------------------------------------------------------------------------


@dataclass
class Contact:
    """One foot on the belt, from heel strike to toe-off."""

    side: int
    strike: float  # heel-strike time
    toe_off: float
    belt_constant: float  # heel x at flat foot = belt_constant - S(t)
    y: float
    yaw: float  # toe-out, radians, positive turns the toes to the left
    strike_pitch: float  # toes up at heel strike (radians, positive number)
    toe_off_pitch: float  # heel up at toe-off (radians, positive number)
    flat_at: float  # share of stance when the foot is flat
    heel_rise_at: float  # share of stance when the heel starts to rise
    clearance: float  # extra ankle lift in the following swing
    tip_roll_at: float = 1.0  # share of stance when the foot rolls onto the tip of the toes
    toe_lift: float = 0.0  # toe segment pitch at toe-off (radians, rolling over the tip)


@dataclass
class StepNoise:
    """Per-step random factors, one row per toe-off."""

    latent: list[FloatArray] = field(default_factory=list)  # TIMING, VIGOUR, LATERAL, PLACE
    amplitude: list[FloatArray] = field(default_factory=list)
    posture: list[FloatArray] = field(default_factory=list)  # radians, see POSTURE_RMS


# Step-to-step variation comes from a few latent factors (each AR(1) over steps, unit
# variance), as a person's strides vary in a few coordinated ways rather than in every
# parameter independently; each parameter adds a small independent residual on top.
TIMING, VIGOUR, LATERAL, PLACE = range(4)
LATENT_PERSISTENCE = 0.8  # stride fluctuations are persistent (Hausdorff et al. 1995)
RESIDUAL = 0.15  # independent part of a parameter's variation, relative to its latent part
# loadings of the per-frame amplitude channels (bounce, sway, pelvic rotation, obliquity,
# left arm, right arm, elbow, lean) on the latent factors
AMPLITUDE_LOADINGS = np.array(
    [
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.5, 0.0, 0.0],
    ]
)


# Slow posture changes (the subject relaxes, looks about, carries the arms differently): AR(1)
# over steps with this persistence; RMS of trunk lean, trunk side bend, head pitch, head yaw,
# and the resting angle of the left and right arm.
POSTURE_PERSISTENCE = 0.95
POSTURE_RMS = np.radians([0.8, 0.5, 1.5, 1.5, 2.0, 2.0])
# The same slow factors also move every other joint a little about all three axes, through a
# fixed random mixing per subject (coordinated, so they add few dimensions): RMS per axis.
# The legs only twist about their own long axes, which leaves the feet where they are.
SYNERGY_RMS = math.radians(0.6)
LEG_TWIST_RMS = math.radians(1.0)

# Typical values (radians, metres) around which the per-step draws scatter.
STRIKE_PITCH = math.radians(18.0)
TOE_OFF_PITCH = math.radians(40.0)  # at 1.1 m/s
TOE_OUT = math.radians(6.0)
TOE_LIFT = math.radians(30.0)
STEP_WIDTH = 0.10
STEP_TIME_CV = 0.018  # stride-time CV of healthy adults is 1.5-2.5 % (Hausdorff et al. 1995)
AMPLITUDE_CV = 0.08


class GaitPlan:
    """Toe-off events, foot contacts and per-step variation, planned a few steps ahead.

    Steps run from one foot's toe-off to the other foot's toe-off (the paper's cut). The
    duration of each step follows the cadence relation at the belt speed when it starts, with
    a seeded, persistent variation led by the latent timing factor.
    """

    def __init__(
        self,
        body: Body,
        belt: BeltTrack,
        rng: np.random.Generator,
        start: float,
        on_toe_off: Callable[[float, int], None] | None = None,
    ) -> None:
        self.body = body
        self.belt = belt
        self.rng = rng
        self.on_toe_off = on_toe_off
        self.toe_offs: list[float] = [start]
        self.sides: list[int] = [LEFT]
        self.stance: list[float] = [stance_fraction(float(belt.speed(start)[0]))]
        self.contacts: tuple[list[Contact], list[Contact]] = ([], [])
        self.forgotten = 0  # toe-offs dropped from the front of the lists (live use)
        # landings a swinging foot already aims at, kept through a re-plan (live use)
        self._in_flight: dict[int, Contact] = {}
        self.noise = StepNoise()
        self.wander = Wander(rng)
        self._draw_step_noise()
        # the feet already on the belt when the plan starts
        self._add_toe_off()
        self._add_toe_off()
        self._add_initial_contacts()

    # -- events ----------------------------------------------------------------------------
    def extend_until(self, t: float) -> None:
        """Plan until every event needed to pose frames up to ``t`` is known."""
        while self.toe_offs[-3] < t:
            self._add_toe_off()

    def _step_time(self, speed: float) -> float:
        cadence = cadence_steps_per_min(max(speed, 0.05), self.body.leg)
        timing = float(self.noise.latent[-1][TIMING]) + RESIDUAL * float(self.rng.normal())
        # a step is half a stride: its CV is the stride CV times sqrt(2) for independent halves
        return 60.0 / cadence * (1.0 + STEP_TIME_CV * timing)

    def _add_toe_off(self) -> None:
        last = self.toe_offs[-1]
        speed = float(self.belt.speed(last)[0])
        self.toe_offs.append(last + self._step_time(speed))
        self.sides.append(1 - self.sides[-1])
        timing = float(self.noise.latent[-1][TIMING])
        self.stance.append(stance_fraction(speed) + 0.004 * (timing + RESIDUAL * self.rng.normal()))
        self._draw_step_noise()
        # the belt controller hears of the step first: a ramp starting now must be known
        # before the belt's future is sampled for the next foot placement
        if self.on_toe_off is not None:
            self.on_toe_off(self.toe_offs[-1], self.sides[-1])
        n = len(self.toe_offs) - 1
        if n >= 2:
            self._add_contact(n - 2)

    def _draw_step_noise(self) -> None:
        phi = LATENT_PERSISTENCE
        previous = self.noise.latent[-1] if self.noise.latent else np.zeros(4)
        latent = phi * previous + math.sqrt(1 - phi**2) * self.rng.normal(size=4)
        self.noise.latent.append(latent)
        residual = RESIDUAL * self.rng.normal(size=len(AMPLITUDE_LOADINGS))
        self.noise.amplitude.append(1.0 + AMPLITUDE_CV * (AMPLITUDE_LOADINGS @ latent + residual))
        rho = POSTURE_PERSISTENCE
        before = self.noise.posture[-1] if self.noise.posture else np.zeros(len(POSTURE_RMS))
        posture = rho * before + math.sqrt(1 - rho**2) * POSTURE_RMS * self.rng.normal(
            size=len(POSTURE_RMS)
        )
        self.noise.posture.append(posture)

    # -- contacts --------------------------------------------------------------------------
    def replan_after(self, t: float) -> float:
        """Plan the steps after ``t`` again (a live belt changed speed since they were planned),
        keeping what the frames from ``t`` on are committed to: the toe-off of the foot on the
        belt, and the strike a swinging foot aims at (the end of its stance is planned again).

        Returns the time up to which the belt's distance must stay as sampled: that strike, or
        ``t`` when no foot is in the air."""
        k = bisect.bisect_right(self.toe_offs, t) - 1
        if k < 0 or k + 2 >= len(self.toe_offs):
            return t
        swinging = self.sides[k]
        landing = next((c for c in self.contacts[swinging] if c.strike > self.toe_offs[k]), None)
        in_flight = landing is not None and landing.strike > t
        keep = k + 1 if in_flight else k + 2
        if keep + 1 >= len(self.toe_offs):
            return t
        end = self.toe_offs[keep]
        for rows in (self.toe_offs, self.sides, self.stance, self.noise.latent):
            del rows[keep + 1 :]
        del self.noise.amplitude[keep + 1 :], self.noise.posture[keep + 1 :]
        for contacts in self.contacts:
            contacts[:] = [c for c in contacts if c.toe_off <= end]
        if not in_flight:
            return t
        assert landing is not None
        self._in_flight[swinging] = landing
        return landing.strike

    def _add_contact(self, n: int) -> None:
        """The stance that follows toe-off ``n`` of the same foot (it ends at toe-off n+2)."""
        tau, tau_end = self.toe_offs[n], self.toe_offs[n + 2]
        landing = self._in_flight.pop(self.sides[n], None)
        if landing is not None:  # its strike stays; its stance ends where the new plan says
            landing.toe_off = max(tau_end, landing.strike + 0.05)
            self.contacts[self.sides[n]].append(landing)
            return
        stance = self.stance[n]
        strike = tau + (1.0 - stance) * (tau_end - tau)
        self.contacts[self.sides[n]].append(
            self._contact(self.sides[n], strike, tau_end, step=n + 1)
        )

    def _contact(self, side: int, strike: float, toe_off: float, step: int) -> Contact:
        """A contact whose variation follows the latent factors of step ``step``."""
        rng = self.rng
        sign = 1.0 if side == LEFT else -1.0
        speed = float(self.belt.speed(strike)[0])
        # a faster walk pushes off harder: more heel rise at toe-off
        push = TOE_OFF_PITCH + math.radians(12.0) * (speed - 1.1)
        drift = self.wander(np.array([strike]))[0]
        latent = self.noise.latent[min(step, len(self.noise.latent) - 1)]

        def vary(factor: int, spread: float) -> float:
            """1 + a relative variation led by one latent factor."""
            return 1.0 + spread * (float(latent[factor]) + RESIDUAL * float(rng.normal()))

        strike_pitch = STRIKE_PITCH * vary(VIGOUR, 0.08)
        toe_off_pitch = push * vary(VIGOUR, 0.06)
        contact = Contact(
            side=side,
            strike=strike,
            toe_off=toe_off,
            belt_constant=0.0,
            y=float(drift[1]) + sign * STEP_WIDTH / 2 * vary(LATERAL, 0.12),
            yaw=sign * TOE_OUT * vary(LATERAL, 0.2),
            strike_pitch=strike_pitch,
            toe_off_pitch=toe_off_pitch,
            flat_at=float(np.clip(0.16 * vary(TIMING, 0.08), 0.1, 0.22)),
            heel_rise_at=float(np.clip(0.55 * vary(TIMING, 0.04), 0.45, 0.65)),
            clearance=0.025 * vary(VIGOUR, 0.1),
            tip_roll_at=float(np.clip(0.86 * vary(TIMING, 0.02), 0.8, 0.92)),
            toe_lift=TOE_LIFT * vary(VIGOUR, 0.1),
        )
        heel_x = self._placement(contact) + 0.012 * (vary(PLACE, 1.0) - 1.0)
        strike_belt = float(self.belt.distance(strike)[0])
        contact.belt_constant = strike_belt + heel_x + float(drift[0])
        return contact

    def _placement(self, contact: Contact) -> float:
        """Heel x at heel strike, relative to the hip, that keeps the longest hip-ankle
        distance of the coming stance as short as possible (the excursion is shared by the
        forward and the backward reach, so the pelvis need not drop more than it must)."""
        body = self.body
        u = np.linspace(0.0, 1.0, 41)
        times = contact.strike + u * (contact.toe_off - contact.strike)
        travel = self.belt.distance(times) - self.belt.distance(contact.strike)
        ankle, *_ = stance_state(body, contact, times, travel)
        hip_height = body.hip_height - 0.02
        shifts = np.linspace(-0.4, 0.4, 321)[:, None]
        reach = (ankle[None, :, 0] + shifts) ** 2 + (hip_height - ankle[None, :, 2]) ** 2
        return float(shifts[np.argmin(reach.max(axis=1)), 0])

    def _add_initial_contacts(self) -> None:
        """Contacts in progress at the start: the right foot is on the belt until toe-off 1
        and the left foot lands before it, so both stance lists start before the plan."""
        t0, t1 = self.toe_offs[0], self.toe_offs[1]
        stance_time = self.stance[0] * 2 * (t1 - t0)
        right_strike = t1 - stance_time
        left_prev = self._contact(LEFT, t0 - stance_time, t0, step=0)
        right = self._contact(RIGHT, right_strike, t1, step=0)
        self.contacts[LEFT].insert(0, left_prev)
        self.contacts[RIGHT].insert(0, right)

    def forget_before(self, t: float) -> None:
        """Drop events, contacts and step factors that ended well before ``t``."""
        keep_from = int(np.searchsorted(self.toe_offs, t - 3.0))
        drop = min(keep_from, len(self.toe_offs) - 8)
        if drop > 0:
            for rows in (self.toe_offs, self.sides, self.stance, self.noise.latent):
                del rows[:drop]
            del self.noise.amplitude[:drop], self.noise.posture[:drop]
            self.forgotten += drop
        for contacts in self.contacts:
            old = sum(1 for c in contacts if c.toe_off < t - 3.0)
            del contacts[: max(0, min(old, len(contacts) - 3))]  # (a negative end drops all)

    # -- phase -----------------------------------------------------------------------------
    def phase(self, t: FloatArray) -> FloatArray:
        """Left-foot gait phase: an integer at every left toe-off, +1 per stride."""
        times = np.asarray(self.toe_offs)
        values = 0.5 * (
            self.forgotten + np.arange(len(times))
        )  # the plan starts with a left toe-off
        return PchipInterpolator(times, values, extrapolate=True)(t)

    def step_values(self, t: FloatArray, rows: list[FloatArray]) -> FloatArray:
        """Per-step values interpolated smoothly over time (one row per toe-off)."""
        times = np.asarray(self.toe_offs)
        data = np.asarray(rows[: len(times)])
        return PchipInterpolator(times, data, axis=0, extrapolate=True)(t)


class Wander:
    """Slow wandering of the subject on the belt: fore-aft and sideways position (m) and
    heading (rad), each a sum of a few slow sinusoids (periods 12-50 s) with random phases.
    Smooth at every time scale a step can see, as a person drifting on a treadmill is."""

    RMS = np.array([0.025, 0.010, math.radians(1.0)])
    COMPONENTS = 3

    def __init__(self, rng: np.random.Generator) -> None:
        shape = (3, self.COMPONENTS)
        self.frequency = 1.0 / rng.uniform(12.0, 50.0, size=shape)
        self.phase = rng.uniform(0.0, 2 * math.pi, size=shape)
        self.amplitude = (self.RMS * math.sqrt(2.0 / self.COMPONENTS))[:, None] * np.ones(shape)

    def __call__(self, t: FloatArray) -> FloatArray:
        """(N, 3): x, y, heading at times ``t``."""
        angle = 2 * math.pi * t[:, None, None] * self.frequency + self.phase
        return (self.amplitude * np.sin(angle)).sum(axis=2)


# -- foot paths ----------------------------------------------------------------------------


@dataclass
class FootPath:
    """Per-frame foot state of one side."""

    ankle: FloatArray  # (N, 3)
    pitch: FloatArray  # (N,) positive = toes down
    toe: FloatArray  # (N,) toe joint angle about the foot's lateral axis
    yaw: FloatArray  # (N,)


def _smoothstep(x: FloatArray) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)


def stance_state(
    body: Body, contact: Contact, t: FloatArray, distance: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Ankle position, pitch, toe angle and yaw of a foot in stance at times ``t``."""
    u = (t - contact.strike) / (contact.toe_off - contact.strike)
    heel_roll = 1.0 - _smoothstep(u / contact.flat_at)
    toe_roll = np.clip((u - contact.heel_rise_at) / (1.0 - contact.heel_rise_at), 0.0, 1.0)
    # toes up on the heel, flat, then the heel rises faster and faster until toe-off
    pitch = -contact.strike_pitch * heel_roll + contact.toe_off_pitch * toe_roll**2.2
    heel_x = contact.belt_constant - distance
    yaw_rot = Rotation.from_rotvec([0.0, 0.0, contact.yaw])
    flat_heel = np.stack([heel_x, np.full_like(t, contact.y), np.zeros_like(t)], axis=1)
    on_ball = pitch > 0
    pivot_local = np.where(on_ball[:, None], body.ball, body.heel)
    pivot_world = flat_heel + yaw_rot.apply(pivot_local - body.heel)
    yaw = np.full_like(t, contact.yaw)
    foot_rot = foot_rotation(yaw, pitch)
    # last, the foot rolls over the tip of the toes: the toe segment pitches about its tip,
    # which stays on the belt, and lifts the ball of the foot before toe-off
    tip_roll = np.clip((u - contact.tip_roll_at) / (1.0 - contact.tip_roll_at), 0.0, 1.0)
    toe_pitch = contact.toe_lift * tip_roll**2
    tip_world = flat_heel + yaw_rot.apply(body.ball + body.tip - body.heel)
    ball_world = tip_world - foot_rotation(yaw, toe_pitch).apply(body.tip)
    pivot_world = np.where((toe_pitch > 0)[:, None], ball_world, pivot_world)
    ankle = pivot_world - foot_rot.apply(pivot_local)
    toe = np.where(on_ball, toe_pitch - pitch, 0.0)
    return ankle, pitch, toe, yaw


def foot_rotation(yaw: FloatArray, pitch: FloatArray) -> Rotation:
    return Rotation.from_euler("ZY", np.stack([yaw, pitch], axis=1))


def _hermite5(
    u: FloatArray,
    p0: FloatArray,
    v0: FloatArray,
    a0: FloatArray,
    p1: FloatArray,
    v1: FloatArray,
    a1: FloatArray | float = 0.0,
) -> FloatArray:
    """Quintic on u in [0, 1] with end positions, (u-)velocities and (u-)accelerations."""
    u = u[:, None]
    u3, u4, u5 = u**3, u**4, u**5
    h0 = 1 - 10 * u3 + 15 * u4 - 6 * u5
    h1 = u - 6 * u3 + 8 * u4 - 3 * u5
    h2 = 0.5 * u**2 - 1.5 * u3 + 1.5 * u4 - 0.5 * u5
    h3 = 0.5 * u3 - u4 + 0.5 * u5
    h4 = -4 * u3 + 7 * u4 - 3 * u5
    h5 = 10 * u3 - 15 * u4 + 6 * u5
    return h0 * p0 + h1 * v0 + h2 * a0 + h3 * a1 + h4 * v1 + h5 * p1


def foot_path(
    body: Body,
    plan: GaitPlan,
    side: int,
    t: FloatArray,
    distance_at: Callable[[FloatArray], FloatArray],
) -> FootPath:
    """Ankle, pitch, toe angle and yaw of one foot at times ``t`` (stance and swing)."""
    n = len(t)
    ankle = np.zeros((n, 3))
    pitch = np.zeros(n)
    toe = np.zeros(n)
    yaw = np.zeros(n)
    contacts = plan.contacts[side]
    strikes = np.array([c.strike for c in contacts])
    # index of the last contact that started at or before each time
    which = np.searchsorted(strikes, t, side="right") - 1
    if which.min() < 0:
        raise WalkerError("internal: frame before the first planned contact")
    for k in np.unique(which):
        contact = contacts[k]
        mask = which == k
        times = t[mask]
        in_stance = times <= contact.toe_off
        idx = np.flatnonzero(mask)
        if in_stance.any():
            ts = times[in_stance]
            a, p, tt, y = stance_state(body, contact, ts, distance_at(ts))
            sel = idx[in_stance]
            ankle[sel], pitch[sel], toe[sel], yaw[sel] = a, p, tt, y
        if (~in_stance).any():
            if k + 1 >= len(contacts):
                raise WalkerError("internal: swing without a planned landing")
            ts = times[~in_stance]
            a, p, tt, y = _swing(body, contact, contacts[k + 1], ts, distance_at)
            sel = idx[~in_stance]
            ankle[sel], pitch[sel], toe[sel], yaw[sel] = a, p, tt, y
    return FootPath(ankle, pitch, toe, yaw)


def _state_vector(
    body: Body, contact: Contact, time: float, distance_at: Callable[[FloatArray], FloatArray]
) -> tuple[FloatArray, FloatArray]:
    """Foot state [x, y, z, pitch, toe, yaw] and its time derivative at one instant."""
    h = 1e-3
    direction = -1.0 if time >= contact.toe_off - 1e-9 else 1.0
    times = np.array([time, time + direction * h])
    a, p, tt, y = stance_state(body, contact, times, distance_at(times))
    state = np.column_stack([a, p, tt, y])
    return state[0], (state[1] - state[0]) / (direction * h)


LIFT_PEAK = (3 / 8) ** 3 * (5 / 8) ** 5
SWING_PUSH_MS2 = 40.0  # forward acceleration of the foot right after toe-off
SWING_CATCH_MS2 = 30.0  # backward acceleration of the foot as it lands (swing retraction)
SWING_SETTLE_S = 0.03  # the foot's rise slows over about this time after toe-off
PITCH_SETTLE_S = 0.012  # and its push-off rotation stops within about this time


def _swing(
    body: Body,
    leaving: Contact,
    landing: Contact,
    t: FloatArray,
    distance_at: Callable[[FloatArray], FloatArray],
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    start, end = leaving.toe_off, landing.strike
    duration = end - start
    s0, d0 = _state_vector(body, leaving, start, distance_at)
    s1, d1 = _state_vector(body, landing, end, distance_at)
    u = np.clip((t - start) / duration, 0.0, 1.0)
    # When the toes leave the belt the ground force vanishes and the foot's acceleration
    # jumps: it is flung forward and stops rising faster. Starting the swing with that
    # acceleration makes toe-off the turning point of the toe's fore-aft path (Zeni) and
    # the peak of the foot's vertical speed (O'Connor), as in real walking.
    a0 = np.zeros(6)
    a0[0] = SWING_PUSH_MS2
    a0[2] = -d0[2] / SWING_SETTLE_S
    a1 = np.zeros(6)
    a1[0] = -SWING_CATCH_MS2  # still being pulled back when the heel lands
    scale = duration**2
    state = _hermite5(u, s0, d0 * duration, a0 * scale, s1, d1 * duration, a1 * scale)
    state[:, 2] += leaving.clearance * u**3 * (1 - u) ** 5 / LIFT_PEAK
    state[:, 3] = _swing_pitch(u, s0[3], d0[3] * duration, s1[3], d1[3] * duration, duration)
    # the toes straighten during the first 40 % of swing rather than over all of it
    toe_u = np.clip(u / 0.4, 0.0, 1.0)
    state[:, 4] = s0[4] * (1 - _smoothstep(toe_u))
    state[:, 2] += _floor_guard(body, state, u)
    return state[:, :3], state[:, 3], state[:, 4], state[:, 5]


def _swing_pitch(
    u: FloatArray, p0: float, v0: float, p1: float, v1: float, duration: float
) -> FloatArray:
    """Foot pitch in swing (u-velocities ``v0``, ``v1``): back to neutral at ``PITCH_NEUTRAL_AT``
    of the swing (the ankle dorsiflexes early, which keeps the toes off the belt), then toes
    up for the heel strike."""
    one = np.ones(1)
    via = PITCH_NEUTRAL_AT
    mid_rate = p1 / (1.0 - via)  # u-rate through neutral towards the strike angle
    a0 = -v0 * duration / PITCH_SETTLE_S  # the push-off rotation dies out quickly
    first = u < via
    out = np.empty_like(u)
    out[first] = _hermite5(
        u[first] / via, p0 * one, v0 * via * one, a0 * via**2 * one, 0.0 * one, mid_rate * via * one
    )[:, 0]
    rest = 1.0 - via
    out[~first] = _hermite5(
        (u[~first] - via) / rest,
        0.0 * one,
        mid_rate * rest * one,
        0.0 * one,
        p1 * one,
        v1 * rest * one,
    )[:, 0]
    return out


PITCH_NEUTRAL_AT = 0.5
FLOOR_MARGIN = 0.006  # metres: the lowest point of a swinging foot stays about this high


def _floor_guard(body: Body, state: FloatArray, u: FloatArray) -> FloatArray:
    """Extra ankle lift that keeps heel, toe joint and toe tip above the belt in swing
    (smooth, and faded out at both ends where the foot meets its stance states)."""
    foot = foot_rotation(state[:, 5], state[:, 3])
    ball = foot.apply(body.ball)
    heel = foot.apply(body.heel)
    tip = ball + (foot * _ry(state[:, 4])).apply(body.tip)
    lowest = state[:, 2] + np.min(np.stack([ball[:, 2], heel[:, 2], tip[:, 2]]), axis=0)
    softness = 0.002
    need = softness * np.logaddexp(0.0, (FLOOR_MARGIN - lowest) / softness)
    fade = _smoothstep(u / 0.12) * _smoothstep((1.0 - u) / 0.12)
    return need * fade


# -- whole-body poses ----------------------------------------------------------------------


@dataclass
class Pose:
    """Poses of a run of frames, ready for a Take."""

    time: FloatArray  # (N,)
    root_position: FloatArray  # (N, 3)
    rotation: FloatArray  # (N, J, 4) local, scalar-last
    local_translation: FloatArray | None  # (N, J, 3) when the pelvis hangs under a ground root
    belt_speed_ms: FloatArray  # (N,)


def _normalise(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frame_rotation(y_axis: FloatArray, z_axis: FloatArray) -> Rotation:
    """The rotation whose local Z is ``z_axis`` and whose local Y is as close to ``y_axis``."""
    z = _normalise(z_axis)
    x = _normalise(np.cross(y_axis, z))
    y = np.cross(z, x)
    return Rotation.from_matrix(np.stack([x, y, z], axis=-1))


def two_link_ik(
    hip: FloatArray, ankle: FloatArray, thigh: float, shank: float, forward: FloatArray
) -> tuple[Rotation, Rotation]:
    """Global thigh and shank rotations putting the ankle at ``ankle`` (knee towards forward).

    In the rest pose both segments hang along -Z with the knee hinge along +Y, so the global
    rotation of a segment is the frame whose Z points from its distal joint to its proximal
    joint and whose Y is the knee's hinge axis.
    """
    reach = ankle - hip
    distance = np.linalg.norm(reach, axis=1)
    down = reach / distance[:, None]
    limited = np.clip(distance, abs(thigh - shank) + 1e-6, (thigh + shank) * (1 - 1e-7))
    hinge = _normalise(np.cross(forward, down))
    along = (thigh**2 - shank**2 + limited**2) / (2 * limited)
    across = np.sqrt(np.maximum(thigh**2 - along**2, 0.0))
    knee = hip + along[:, None] * down + across[:, None] * np.cross(down, hinge)
    reached = hip + limited[:, None] * down
    return (
        _frame_rotation(hinge, hip - knee),
        _frame_rotation(hinge, knee - reached),
    )


def _soft_min(*values: FloatArray, softness: float) -> FloatArray:
    stacked = -np.stack(values) / softness
    top = stacked.max(axis=0)
    return -softness * (top + np.log(np.exp(stacked - top).sum(axis=0)))


def _ry(angle: FloatArray) -> Rotation:
    return Rotation.from_rotvec(np.outer(angle, [0.0, 1.0, 0.0]))


def _zxy(yaw: FloatArray, roll: FloatArray, pitch: FloatArray) -> Rotation:
    return Rotation.from_euler("ZXY", np.stack([yaw, roll, pitch], axis=1))


def _fraction(rotation: Rotation, share: float) -> Rotation:
    return Rotation.from_rotvec(rotation.as_rotvec() * share)


DEG = math.pi / 180.0
REPLAN_SPEED_MS = 0.02  # a live belt this much off the speed a plan was made for: plan again
REACH_LIMIT = 0.998  # the hip-ankle distance stays below this share of the leg length


class GaitEngine:
    """A walking subject on a belt whose speed is ``speed_ms(t)``; poses on demand, in order."""

    def __init__(
        self,
        template: Template,
        skeleton: Skeleton,
        speed_ms: Callable[[float], float],
        rate_hz: float,
        seed: int,
        *,
        start: float = -3.0,
        on_toe_off: Callable[[float, int], None] | None = None,
        forget: bool = False,
        follow_live_belt: bool = False,
    ) -> None:
        self.body = body_from(template, skeleton)
        self.forget = forget  # live streams drop the past; a take keeps it for its ground truth
        # a live belt's speed is read when a step is planned, up to two steps ahead: re-read
        # it at every call and plan again when it changed, as a person adapts within a step
        self.follow_live_belt = follow_live_belt
        self.rate_hz = rate_hz
        self.belt = BeltTrack(speed_ms, 1.0 / rate_hz, start - 3.0)
        self.rng = np.random.default_rng(seed)
        self.plan = GaitPlan(self.body, self.belt, self.rng, start, on_toe_off)
        mixing = np.random.default_rng([seed, 0x5AFE])
        factors = len(POSTURE_RMS)
        self.synergy = {
            name: mixing.normal(0.0, SYNERGY_RMS / math.sqrt(factors), size=(3, factors))
            for name in skeleton.names
        }

    # -- one chunk of frames ---------------------------------------------------------------
    def pose(self, t: FloatArray) -> Pose:
        """Poses at times ``t`` (ascending; later calls must not go back in time)."""
        t = np.asarray(t, dtype=np.float64)
        body, plan = self.body, self.plan
        if self.forget:
            plan.forget_before(float(t[0]))
            self.belt.forget_before(float(t[0]) - 4.0)
        if self.follow_live_belt:
            self._follow_belt(float(t[0]))
        plan.extend_until(float(t[-1]) + 0.5)
        speed = self.belt.speed(t)
        psi = plan.phase(t)
        amp = plan.step_values(t, plan.noise.amplitude)
        posture = plan.step_values(t, plan.noise.posture)
        drift = plan.wander(t)
        feet = [foot_path(body, plan, side, t, self.belt.distance) for side in (LEFT, RIGHT)]

        heading = drift[:, 2]
        two_pi = 2 * math.pi
        pelvis_yaw = -(3.0 + 2.0 * speed) * DEG * amp[:, 2] * np.cos(two_pi * (psi - 0.38))
        pelvis_roll = 3.5 * DEG * amp[:, 3] * np.cos(two_pi * (psi - 0.60))
        pelvis_tilt = 1.5 * DEG * np.cos(2 * two_pi * (psi - 0.10))
        pelvis_rot = _zxy(heading + pelvis_yaw, pelvis_roll, pelvis_tilt)

        bounce = (0.012 + 0.008 * speed) * amp[:, 0]
        pelvis = np.empty((len(t), 3))
        pelvis[:, 0] = drift[:, 0] + 0.008 * np.cos(2 * two_pi * (psi - 0.3))
        pelvis[:, 1] = drift[:, 1] + (0.022 - 0.006 * speed) * amp[:, 1] * np.cos(
            two_pi * (psi - 0.69)
        )
        nominal = body.pelvis_height - 0.01 - bounce * 0.5 * (1 + np.cos(2 * two_pi * (psi - 0.44)))
        pelvis[:, 2] = _soft_min(
            nominal, *self._reach_caps(pelvis, pelvis_rot, feet), softness=0.006
        )

        thorax_yaw = heading - 0.4 * pelvis_yaw
        lean = (2.0 + 2.5 * (speed - 1.0)) * DEG * amp[:, 7] + posture[:, 0]
        thorax_rot = _zxy(thorax_yaw, -0.5 * pelvis_roll + posture[:, 1], lean)
        head_rot = _zxy(
            heading + 0.1 * pelvis_yaw + posture[:, 3],
            np.zeros_like(t),
            1.0 * DEG * np.cos(2 * two_pi * (psi - 0.2)) + posture[:, 2],
        )

        globals_: dict[str, Rotation] = {body.roles.pelvis: pelvis_rot}
        locals_: dict[str, Rotation] = {}
        self._trunk(globals_, locals_, pelvis_rot, thorax_rot, head_rot)
        self._arms(globals_, locals_, thorax_yaw, psi, speed, amp, posture[:, 4:6])
        self._legs(globals_, pelvis, pelvis_rot, feet)
        self._synergies(globals_, locals_, posture / POSTURE_RMS)
        rotation = self._local_rotations(globals_, locals_, len(t))

        skeleton = body.skeleton
        if body.roles.ground is not None:
            translation = np.broadcast_to(skeleton.offsets, (len(t), skeleton.n_joints, 3)).copy()
            translation[:, body.index[body.roles.pelvis]] = pelvis
            return Pose(t, np.zeros((len(t), 3)), rotation, translation, speed)
        return Pose(t, pelvis, rotation, None, speed)

    def _follow_belt(self, now: float) -> None:
        sampled = self.belt.sampled_speed(now)
        if sampled is None or abs(self.belt.read_now(now) - sampled) <= REPLAN_SPEED_MS:
            return
        committed = self.plan.replan_after(now)
        # past the strike too: the landing's speed is taken over the millisecond after it
        self.belt.resample_after(max(now, committed + 0.01))

    def _synergies(
        self, globals_: dict[str, Rotation], locals_: dict[str, Rotation], factors: FloatArray
    ) -> None:
        """Small coordinated offsets on every joint the feet do not depend on."""
        roles = self.body.roles
        legs = {side.foot for side in (roles.left, roles.right)}
        toes = {side.toe for side in (roles.left, roles.right)}
        twist_only = {n for side in (roles.left, roles.right) for n in (side.thigh, side.shank)}
        for name, mixing in self.synergy.items():
            if name in legs or name == roles.pelvis:
                continue
            offset = factors @ mixing.T
            if name in twist_only:  # about the segment's own axis: knee and ankle stay put
                offset[:, :2] = 0.0
                offset[:, 2] *= LEG_TWIST_RMS / SYNERGY_RMS
            elif name in toes:  # roll about the toes' long axis: the tip barely moves
                offset[:, 1:] = 0.0
            change = Rotation.from_rotvec(offset)
            if name in globals_:
                globals_[name] = globals_[name] * change
            elif name in locals_:
                locals_[name] = locals_[name] * change

    def _reach_caps(
        self, pelvis: FloatArray, pelvis_rot: Rotation, feet: list[FootPath]
    ) -> list[FloatArray]:
        """Highest pelvis height per frame at which each leg still reaches its ankle."""
        body = self.body
        limit = REACH_LIMIT * body.leg
        caps = []
        for side, foot in zip((LEFT, RIGHT), feet, strict=True):
            hip_from_pelvis = pelvis_rot.apply(body.hip_offset[side])
            horizontal = foot.ankle[:, :2] - (pelvis[:, :2] + hip_from_pelvis[:, :2])
            room = np.sqrt(np.maximum(limit**2 - (horizontal**2).sum(axis=1), 1e-6))
            caps.append(foot.ankle[:, 2] - hip_from_pelvis[:, 2] + room)
        return caps

    def _trunk(
        self,
        globals_: dict[str, Rotation],
        locals_: dict[str, Rotation],
        pelvis_rot: Rotation,
        thorax_rot: Rotation,
        head_rot: Rotation,
    ) -> None:
        roles = self.body.roles
        spine_share = _fraction(pelvis_rot.inv() * thorax_rot, 1.0 / len(roles.spine))
        for name in roles.spine:
            locals_[name] = spine_share
        neck_chain = (*roles.neck, roles.head)
        neck_share = _fraction(thorax_rot.inv() * head_rot, 1.0 / len(neck_chain))
        for name in neck_chain:
            locals_[name] = neck_share

    def _arms(
        self,
        globals_: dict[str, Rotation],
        locals_: dict[str, Rotation],
        thorax_yaw: FloatArray,
        psi: FloatArray,
        speed: FloatArray,
        amp: FloatArray,
        rest: FloatArray,
    ) -> None:
        roles = self.body.roles
        swing = (10.0 + 14.0 * (speed - 1.0)) * DEG
        two_pi = 2 * math.pi
        for i, (side, forward_at, k) in enumerate(((roles.left, 0.88, 4), (roles.right, 0.38, 5))):
            sign = 1.0 if side is roles.left else -1.0
            wave = np.cos(two_pi * (psi - forward_at))
            pitch = 3.0 * DEG + rest[:, i] - swing * amp[:, k] * wave
            elbow = (15.0 + 12.0 * (speed - 0.5) * 0.5 * (1 + wave) * amp[:, 6]) * DEG
            upper = _zxy(thorax_yaw, np.full_like(psi, sign * 6.0 * DEG), pitch)
            globals_[side.upper_arm] = upper
            globals_[side.forearm] = upper * _ry(-elbow)
            # the shoulder girdle rides along with the arm (a little elevation and
            # protraction), and the wrist flexes a little more as the arm swings forward
            girdle = np.stack(
                [sign * 2.0 * DEG * wave, np.zeros_like(psi), sign * 3.0 * DEG * wave], 1
            )
            locals_[side.clavicle] = Rotation.from_rotvec(girdle)
            locals_[side.hand] = _ry(-(8.0 + 4.0 * wave) * DEG)

    def _legs(
        self,
        globals_: dict[str, Rotation],
        pelvis: FloatArray,
        pelvis_rot: Rotation,
        feet: list[FootPath],
    ) -> None:
        body = self.body
        heading = pelvis_rot.as_euler("ZXY")[:, 0]
        for side, foot in zip((LEFT, RIGHT), feet, strict=True):
            names = body.roles.left if side == LEFT else body.roles.right
            hip = pelvis + pelvis_rot.apply(body.hip_offset[side])
            knee_yaw = 0.5 * (heading + foot.yaw)
            forward = np.stack([np.cos(knee_yaw), np.sin(knee_yaw), np.zeros_like(knee_yaw)], 1)
            thigh, shank = two_link_ik(hip, foot.ankle, body.thigh, body.shank, forward)
            foot_rot = foot_rotation(foot.yaw, foot.pitch)
            globals_[names.thigh] = thigh
            globals_[names.shank] = shank
            globals_[names.foot] = foot_rot
            globals_[names.toe] = foot_rot * _ry(foot.toe)

    def _local_rotations(
        self, globals_: dict[str, Rotation], locals_: dict[str, Rotation], n: int
    ) -> FloatArray:
        """Local rotations of every joint: from its global where one is set, else its local
        (identity when neither), walking parents first."""
        skeleton = self.body.skeleton
        identity = Rotation.identity(n)
        out = np.empty((n, skeleton.n_joints, 4))
        world: list[Rotation] = []
        for j, name in enumerate(skeleton.names):
            parent = world[skeleton.parents[j]] if j > 0 else identity
            if name in globals_:
                local = parent.inv() * globals_[name]
                world.append(globals_[name])
            else:
                local = locals_.get(name, identity)
                world.append(parent * local)
            out[:, j] = local.as_quat()
        # local joint rotations of walking stay well below 180 degrees, so w >= 0 keeps every
        # track continuous and does not depend on where a chunk of frames starts
        out[out[..., 3] < 0] *= -1.0
        return out
