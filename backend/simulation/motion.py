"""Upper-body kinematics for simulated people: rest pose, gestures, sway and tracker noise.

A person is a two-link arm per side (shoulder -> elbow -> hand) in the bundle's body frame
(x to the person's left, y forward, z up, origin between the shoulders). Gestures are
authored as keyframed *hand targets* in arm-length units, interpolated with a minimum-jerk
profile and turned into elbow positions by two-link inverse kinematics, so limb lengths stay
constant and every person's motion scales with their own arm (nothing downstream may assume
a fixed arm length). Per-person style (amplitude, speed, handedness, rest posture) and
per-repetition jitter keep two waves by the same person similar but never identical.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from backend.demonstrations.bundle import N_CHANNELS
from backend.simulation.recorded import RECORDED_CLASS, GestureRecordings

LEFT, RIGHT = 1, -1  # side sign: the left arm lies at +x

# Pose = (hand target, elbow hint) per arm in arm-length units, "lateral" measured outward
# from the body midline (so the same pose mirrors onto both arms). The hint is the direction
# the elbow bends towards. Values were eyeballed against the MSR Action3D skeletons in
# shared/data (rest hand ~0.6 m below the shoulders, elbow ~0.27 m).
Vec = tuple[float, float, float]
ArmPose = tuple[Vec, Vec]

REST: ArmPose = ((0.33, 0.08, -0.93), (0.4, -0.3, 0.0))
POSES: dict[str, ArmPose] = {
    "rest": REST,
    "wave_up": ((0.55, 0.15, 0.33), (1.0, -0.2, -0.4)),
    "head_top": ((0.06, 0.04, 0.47), (1.0, 0.3, 0.2)),
    "arms_up": ((0.4, 0.1, 0.93), (1.0, 0.0, 0.0)),
    "clap_in": ((0.03, 0.5, -0.22), (1.0, 0.0, -0.6)),
    "clap_out": ((0.24, 0.46, -0.2), (1.0, 0.0, -0.6)),
    "thumb_up": ((0.3, 0.55, -0.05), (0.6, 0.0, -1.0)),
    "face": ((0.07, 0.3, 0.18), (0.6, 0.3, -1.0)),
    "slump": ((0.16, 0.22, -0.86), (0.3, 0.1, 0.0)),
    "happy_v": ((0.78, 0.16, 0.6), (1.0, -0.1, -0.3)),
    "cross": ((-0.12, 0.3, -0.42), (0.5, 1.0, -0.6)),
    "cross_top": ((-0.08, 0.24, -0.34), (0.5, 1.0, -0.6)),
    "hips": ((0.44, -0.05, -0.55), (1.0, -0.3, 0.0)),
    "fists_chest": ((0.2, 0.38, -0.15), (1.0, 0.0, -0.6)),
    "palms_up": ((0.38, 0.45, -0.45), (0.5, -0.2, -1.0)),
    "offer": ((0.2, 0.75, -0.25), (0.6, 0.0, -1.0)),
    "point": ((0.25, 0.85, -0.05), (0.6, 0.0, -1.0)),
    "beat": ((0.3, 0.32, -0.55), (0.6, -0.2, -1.0)),
    "scratch": ((0.1, 0.2, 0.22), (1.0, 0.2, -0.3)),
    "mouth": ((0.06, 0.28, 0.05), (0.7, 0.2, -1.0)),
    "arm_side": ((0.6, 0.05, -0.75), (1.0, -0.2, 0.0)),
    "one_up": ((0.35, 0.2, 0.9), (1.0, 0.0, 0.0)),
    "nose": ((0.02, 0.3, 0.1), (0.8, 0.2, -1.0)),
    "clasp": ((0.04, 0.3, -0.62), (0.8, -0.2, -0.3)),
    "wave_high": ((0.45, 0.12, 0.85), (1.0, 0.0, 0.0)),
    "wave_low": ((0.35, 0.4, 0.0), (1.0, -0.2, -0.6)),
    "head_side": ((0.2, 0.03, 0.3), (1.0, 0.2, 0.0)),
    "forehead": ((0.05, 0.2, 0.3), (1.0, 0.4, -0.2)),
    "arms_v": ((0.68, 0.1, 0.75), (1.0, -0.1, 0.0)),
    "arms_fwd_up": ((0.35, 0.5, 0.75), (1.0, 0.0, -0.3)),
    "hip": ((0.42, -0.04, -0.6), (1.0, -0.4, 0.0)),
}


@dataclass(frozen=True)
class MotionStyle:
    """How one person moves. Lengths in metres, factors relative to an average person."""

    arm_m: float = 0.62
    upper_arm_share: float = 0.47
    shoulder_half_width_share: float = 0.3
    dominant_side: int = RIGHT
    amplitude: float = 1.0
    speed: float = 1.0
    rest_offset: Vec = (0.0, 0.0, 0.0)
    sway_m: float = 0.008
    sway_period_s: float = 6.0
    tilt_deg: tuple[float, float] = (0.0, 0.0)  # (yaw, pitch) of the tracker's body frame
    variant_seed: int = 0  # which versions of a gesture this person favours

    @classmethod
    def draw(cls, rng: np.random.Generator, *, arm_m: float, arm_spread: float) -> MotionStyle:
        """A random person around ``arm_m`` (relative spread ``arm_spread``)."""
        return cls(
            arm_m=float(arm_m * np.clip(rng.normal(1.0, arm_spread), 0.75, 1.25)),
            upper_arm_share=float(rng.uniform(0.44, 0.5)),
            shoulder_half_width_share=float(rng.uniform(0.27, 0.33)),
            dominant_side=RIGHT if rng.random() < 0.85 else LEFT,
            amplitude=float(np.clip(rng.lognormal(0.0, 0.18), 0.65, 1.5)),
            speed=float(np.clip(rng.lognormal(0.0, 0.15), 0.7, 1.4)),
            # Three scales, so three numbers.
            rest_offset=cast(Vec, tuple(float(v) for v in rng.normal(0.0, [0.03, 0.04, 0.02]))),
            sway_m=float(rng.uniform(0.004, 0.014)),
            sway_period_s=float(rng.uniform(4.0, 9.0)),
            tilt_deg=(float(rng.normal(0.0, 4.0)), float(rng.normal(3.0, 4.0))),
            variant_seed=int(rng.integers(0, 2**31)),
        )

    def variant(self, gesture: str, variants: tuple[str, ...], rng: np.random.Generator) -> str:
        """One version of ``gesture``, drawn from this person's fixed (Dirichlet) preferences:
        most people have a favourite way to wave, but not everyone the same one."""
        seed = [self.variant_seed, *gesture.encode()]
        weights = np.random.default_rng(seed).dirichlet(np.full(len(variants), 0.7))
        return variants[int(rng.choice(len(variants), p=weights))]


# A keyframe: time since the gesture start (s) and both arms' poses (None = rest).
Keyframe = tuple[float, ArmPose | None, ArmPose | None]


class Body:
    """A person's arm kinematics: turns keyframed poses into 12-channel frames.

    ``recorded``: the recordings this person's gestures are drawn from and the subject they
    move as (:mod:`backend.simulation.recorded`); ``None``: every gesture keyframed.
    """

    def __init__(
        self, style: MotionStyle, *, recorded: tuple[GestureRecordings, int] | None = None
    ) -> None:
        self.style = style
        self.recorded = recorded
        self.arm_m = style.arm_m
        self.upper_m = style.arm_m * style.upper_arm_share
        self.fore_m = style.arm_m - self.upper_m
        half = style.shoulder_half_width_share * style.arm_m
        yaw, pitch = np.radians(style.tilt_deg)
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        # Positive pitch leans forward: points below the shoulders swing back (-y), above forward.
        rx = np.array(
            [[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]]
        )
        self._tilt = rz @ rx
        self.shoulders = {LEFT: np.array([half, 0.0, 0.0]), RIGHT: np.array([-half, 0.0, 0.0])}

    # -- poses -------------------------------------------------------------------------

    def rest_pose(self) -> ArmPose:
        (lat, fwd, up), hint = REST
        dl, df, du = self.style.rest_offset
        return ((lat + dl, fwd + df, up + du), hint)

    def to_metres(self, pose: ArmPose, side: int) -> tuple[np.ndarray, np.ndarray]:
        (lat, fwd, up), (hl, hf, hu) = pose
        target = np.array([side * lat, fwd, up]) * self.arm_m
        hint = np.array([side * hl, hf, hu])
        return target, hint

    def rest_frames(self, n: int) -> np.ndarray:
        rest = self.rest_pose()
        return self.frames_from_keyframes([(0.0, rest, rest)], n=n, rate_hz=1.0)

    # -- synthesis ---------------------------------------------------------------------

    def frames_from_keyframes(self, keys: list[Keyframe], *, n: int, rate_hz: float) -> np.ndarray:
        """Minimum-jerk interpolation between keyframes, then IK: ``(n, 12)`` frames."""
        t = np.arange(n) / rate_hz
        times = np.array([k[0] for k in keys])
        out = np.empty((n, N_CHANNELS))
        rest = self.rest_pose()
        for side, col in ((LEFT, 0), (RIGHT, 6)):
            poses = [(k[1] if side == LEFT else k[2]) or rest for k in keys]
            metric = [self.to_metres(p, side) for p in poses]
            targets = np.array([m[0] for m in metric])
            hints = np.array([m[1] for m in metric])
            tgt = _min_jerk(t, times, targets)
            hnt = _min_jerk(t, times, hints)
            hand, elbow = self._ik(self.shoulders[side], tgt, hnt)
            out[:, col : col + 3] = hand
            out[:, col + 3 : col + 6] = elbow
        # The tracker's body frame is never quite the person's: a fixed yaw and forward lean.
        return (out.reshape(-1, 4, 3) @ self._tilt.T).reshape(-1, N_CHANNELS)

    def _ik(
        self, shoulder: np.ndarray, target: np.ndarray, hint: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        u, f = self.upper_m, self.fore_m
        rel = target - shoulder
        d = np.linalg.norm(rel, axis=1, keepdims=True)
        n = rel / np.maximum(d, 1e-9)
        # Out-of-reach targets are pulled in: a real arm just stretches as far as it can.
        d = np.clip(d, abs(u - f) + 0.02 * (u + f), 0.995 * (u + f))
        cos_a = np.clip((u * u + d * d - f * f) / (2 * u * d), -1.0, 1.0)
        p = hint - np.sum(hint * n, axis=1, keepdims=True) * n
        pn = np.linalg.norm(p, axis=1, keepdims=True)
        fallback = np.cross(n, np.array([0.0, 0.0, 1.0]))
        p = np.where(pn > 1e-6, p / np.maximum(pn, 1e-9), fallback)
        elbow = shoulder + u * (cos_a * n + np.sqrt(1 - cos_a**2) * p)
        hand = shoulder + d * n
        return hand, elbow


def _min_jerk(t: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Piecewise minimum-jerk (10s^3 - 15s^4 + 6s^5) through ``values`` at ``times``."""
    if len(times) == 1:
        return np.repeat(values[:1], len(t), axis=0)
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    t0, t1 = times[seg], times[seg + 1]
    s = np.clip((t - t0) / np.maximum(t1 - t0, 1e-9), 0.0, 1.0)
    s = s**3 * (10 - 15 * s + 6 * s * s)
    return values[seg] + s[:, None] * (values[seg + 1] - values[seg])


# --------------------------------------------------------------------------- gestures

GESTURES = (
    "wave", "touch_head", "raise_arms", "clap", "thumbs_up",
    "sad_face", "sad_slump", "happy", "angry_cross", "angry_hips", "angry_fists",
    "palms_up", "offer", "point", "beat", "scratch", "hand_to_mouth", "swing", "raise_one",
    "touch_nose", "partial_wave", "partial_touch_head", "clasp", "hand_on_hip",
)  # fmt: skip


def _jitter(pose: ArmPose, rng: np.random.Generator, sd: float, reach: float = 1.0) -> ArmPose:
    (a, b, c), hint = pose
    (ra, rb, rc), _ = REST
    # Reach < 1 stops short of the authored target (a lazier, smaller version of the move).
    target: Vec = (
        ra + reach * (a - ra) + rng.normal(0.0, sd),
        rb + reach * (b - rb) + rng.normal(0.0, sd),
        rc + reach * (c - rc) + rng.normal(0.0, sd),
    )
    return (target, hint)


def _draw_side(style: MotionStyle, rng: np.random.Generator) -> int:
    """The arm of a one-arm gesture: the dominant one, now and then the other."""
    return style.dominant_side if rng.random() < 0.9 else -style.dominant_side


def gesture_keyframes(
    name: str, *, style: MotionStyle, rng: np.random.Generator, side: int | None = None
) -> list[Keyframe]:
    """Keyframes of one repetition of a named gesture, starting and ending at rest.

    ``side`` picks the arm for one-arm gestures (default: the person's dominant arm, with a
    small chance of the other). Durations scale with the person's speed, oscillation sizes
    with their amplitude, and every repetition draws its own timing and target jitter.
    """
    if name not in GESTURES:
        raise ValueError(f"unknown gesture {name!r}; known: {', '.join(GESTURES)}")
    if side is None:
        side = _draw_side(style, rng)
    speed = style.speed * float(np.clip(rng.normal(1.0, 0.08), 0.85, 1.2))
    amp = style.amplitude * float(np.clip(rng.normal(1.0, 0.12), 0.7, 1.35))
    reach = float(np.clip(rng.normal(1.0, 0.06), 0.82, 1.08))

    def dur(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi)) / speed

    def P(key: str, sd: float = 0.025) -> ArmPose:
        return _jitter(POSES[key], rng, sd, reach)

    def shift(pose: ArmPose, d_lat: float = 0.0, d_fwd: float = 0.0, d_up: float = 0.0) -> ArmPose:
        (a, b, c), hint = pose
        return ((a + d_lat, b + d_fwd, c + d_up), hint)

    def one(pose: ArmPose | None) -> tuple[ArmPose | None, ArmPose | None]:
        return (pose, None) if side == LEFT else (None, pose)

    keys: list[Keyframe] = [(0.0, None, None)]
    t = 0.0

    def add(d: float, left: ArmPose | None, right: ArmPose | None) -> None:
        nonlocal t
        t += d
        keys.append((t, left, right))

    def oscillate(
        base: ArmPose, *, both: bool, axis: int, size: float, n: int, half_s: tuple[float, float]
    ) -> None:
        for i in range(n * 2):
            d = [0.0, 0.0, 0.0]
            d[axis] = (size if i % 2 == 0 else -size) * amp * float(rng.uniform(0.8, 1.2))
            pose = shift(base, *d)
            add(dur(*half_s), *((pose, pose) if both else one(pose)))

    if name in ("wave", "partial_wave"):
        how = style.variant("wave", ("forearm", "high", "low", "flap"), rng)
        base = P(
            {"forearm": "wave_up", "high": "wave_high", "low": "wave_low", "flap": "wave_up"}[how]
        )
        if name == "partial_wave":
            base = shift(base, 0.0, 0.0, -0.35)
        add(dur(0.45, 0.75), *one(base))
        if how == "flap":  # the hand flaps at the wrist: the tracked hand barely moves
            oscillate(
                base, both=False, axis=2, size=0.04, n=int(rng.integers(3, 6)), half_s=(0.1, 0.16)
            )
        else:
            size = {"forearm": 0.16, "high": 0.2, "low": 0.09}[how]
            oscillate(
                base, both=False, axis=0, size=size, n=int(rng.integers(2, 5)), half_s=(0.15, 0.25)
            )
        add(dur(0.15, 0.3), *one(base))
    elif name in ("touch_head", "partial_touch_head"):
        how = style.variant("touch_head", ("top", "side", "forehead", "both"), rng)
        top = P(
            {"top": "head_top", "side": "head_side", "forehead": "forehead", "both": "head_top"}[
                how
            ],
            0.02,
        )
        if name == "partial_touch_head":
            top = shift(top, 0.15, 0.1, -0.35)
        both = how == "both"
        add(dur(0.55, 0.9), *((top, top) if both else one(top)))
        if rng.random() < 0.4:  # a couple of pats
            oscillate(
                top, both=both, axis=2, size=0.04, n=int(rng.integers(1, 3)), half_s=(0.12, 0.2)
            )
        add(dur(0.3, 1.0), *((top, top) if both else one(top)))
    elif name == "raise_arms":
        how = style.variant("raise_arms", ("arms_up", "arms_v", "arms_fwd_up"), rng)
        up = P(how, 0.03)
        add(dur(0.6, 1.0), up, shift(up, float(rng.normal(0, 0.03))))
        add(dur(0.4, 1.3), up, up)
    elif name == "raise_one":
        up = P("one_up", 0.03)
        add(dur(0.5, 0.9), *one(up))
        add(dur(0.3, 1.0), *one(up))
    elif name == "clap":
        cin, cout = P("clap_in", 0.015), P("clap_out", 0.015)
        add(dur(0.4, 0.65), cout, cout)
        for _ in range(int(rng.integers(2, 6))):
            add(dur(0.1, 0.18), cin, cin)
            add(dur(0.1, 0.18), cout, cout)
    elif name == "thumbs_up":
        p = P("thumb_up")
        add(dur(0.4, 0.7), *one(p))
        add(dur(0.5, 1.0), *one(p))
    elif name == "sad_face":
        f = P("face", 0.02)
        add(dur(0.7, 1.1), f, f)
        held = shift(f, 0.0, 0.02, -0.03)  # held, barely moving
        add(dur(0.9, 1.8), held, held)
    elif name == "sad_slump":
        s = P("slump", 0.02)
        add(dur(0.8, 1.2), s, s)
        held = shift(s, 0.0, 0.02, -0.02)
        add(dur(0.9, 1.8), held, held)
    elif name == "happy":
        v = P("happy_v", 0.04)
        add(dur(0.45, 0.7), v, v)
        for i in range(int(rng.integers(3, 7))):  # lively bouncing, arms out of phase
            d = 0.09 * amp * float(rng.uniform(0.7, 1.3))
            add(
                dur(0.13, 0.22),
                shift(v, 0, 0, d if i % 2 else -d),
                shift(v, 0, 0, -d if i % 2 else d),
            )
        add(dur(0.15, 0.3), v, v)
    elif name == "angry_cross":
        a, b = P("cross", 0.02), P("cross_top", 0.02)
        left, right = (a, b) if side == RIGHT else (b, a)  # the dominant arm goes on top
        add(dur(0.6, 0.9), left, right)
        add(dur(0.8, 1.8), left, right)
    elif name == "angry_hips":
        h = P("hips", 0.02)
        add(dur(0.6, 0.9), h, h)
        add(dur(0.8, 1.8), h, h)
    elif name == "angry_fists":
        c = P("fists_chest", 0.02)
        add(dur(0.45, 0.7), c, c)
        for _ in range(int(rng.integers(2, 4))):  # two or three tense shakes down
            low = shift(c, 0.0, 0.0, -0.08 * amp)
            add(dur(0.12, 0.2), low, low)
            add(dur(0.12, 0.2), c, c)
        add(dur(0.4, 1.0), c, c)
    elif name == "palms_up":
        p = P("palms_up")
        add(dur(0.4, 0.7), p, p)
        add(dur(0.3, 0.8), p, p)
    elif name in ("offer", "point"):
        p = P(name)
        add(dur(0.45, 0.75), *one(p))
        add(dur(0.3, 0.8), *one(p))
    elif name == "beat":  # small talk-along hand motion
        p = _jitter(POSES["beat"], rng, 0.04, reach * float(rng.uniform(0.35, 0.8)))
        add(dur(0.3, 0.5), *one(p))
        oscillate(p, both=False, axis=2, size=0.035, n=int(rng.integers(1, 3)), half_s=(0.15, 0.25))
    elif name in ("scratch", "hand_to_mouth", "touch_nose"):
        key = {"scratch": "scratch", "hand_to_mouth": "mouth", "touch_nose": "nose"}[name]
        p = P(key, 0.03)
        add(dur(0.5, 0.8), *one(p))
        if name == "scratch":
            oscillate(
                p, both=False, axis=0, size=0.02, n=int(rng.integers(2, 4)), half_s=(0.08, 0.14)
            )
        add(dur(0.3, 1.2), *one(p))
    elif name == "clasp":  # waiting with the hands clasped in front
        c = P("clasp", 0.03)
        add(dur(0.7, 1.1), c, c)
        add(dur(1.0, 3.5), shift(c, 0.0, 0.01, 0.01), shift(c, 0.0, 0.01, 0.01))
    elif name == "hand_on_hip":
        h = P("hip", 0.03)
        add(dur(0.6, 1.0), *one(h))
        add(dur(1.0, 3.0), *one(h))
    elif name == "swing":  # both arms swing a little (fidgeting)
        for _ in range(int(rng.integers(2, 5))):
            fwd = float(rng.uniform(0.08, 0.2)) * amp
            add(dur(0.3, 0.5), shift(REST, 0, fwd, 0.02), shift(REST, 0, -fwd, 0.02))
            add(dur(0.3, 0.5), shift(REST, 0, -fwd, 0.02), shift(REST, 0, fwd, 0.02))
    add(dur(0.45, 0.8), None, None)
    return keys


def gesture_frames(
    body: Body, name: str, *, rate_hz: float, rng: np.random.Generator, side: int | None = None
) -> np.ndarray:
    """One repetition of a gesture as clean ``(n, 12)`` frames, first and last at rest: a
    recording when the body has recordings of the gesture, else keyframed."""
    if body.recorded is not None and name in RECORDED_CLASS:
        recordings, subject = body.recorded
        if side is None:
            side = _draw_side(body.style, rng)
        frames = recordings.frames(
            name,
            subject=subject,
            rest=body.rest_frames(1)[0],
            forearm_m=body.fore_m,
            side=side,
            speed=body.style.speed,
            rate_hz=rate_hz,
            rng=rng,
        )
        if frames is not None:
            return frames
    keys = gesture_keyframes(name, style=body.style, rng=rng, side=side)
    n = int(np.ceil(keys[-1][0] * rate_hz)) + 1
    return body.frames_from_keyframes(keys, n=n, rate_hz=rate_hz)


# --------------------------------------------------------------------------- posture and noise


def add_sway(
    frames: np.ndarray, *, style: MotionStyle, rate_hz: float, rng: np.random.Generator
) -> None:
    """Slow postural sway (the whole upper body drifts a centimetre or so), in place."""
    n = len(frames)
    t = np.arange(n) / rate_hz
    drift = np.zeros((n, 3))
    for axis, scale in ((0, 0.6), (1, 1.0), (2, 0.3)):
        for k in (1.0, 2.3):
            period = style.sway_period_s * k * float(rng.uniform(0.8, 1.25))
            drift[:, axis] += (
                scale
                * style.sway_m
                / k
                * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
            )
    frames += np.tile(drift, 4)


def add_tracker_noise(
    frames: np.ndarray,
    *,
    rate_hz: float,
    jitter_m: float,
    dropout_rate: float,
    partial_null_rate: float,
    dropout_burst_s: float,
    swaps_per_min: float,
    outliers_per_min: float = 0.0,
    rng: np.random.Generator,
) -> np.ndarray:
    """Degrade clean frames as an RGB-D skeleton tracker does; returns the ``lost`` mask.

    Jitter is white noise plus a smoothed component; lost frames come in bursts (whole
    frames NaN, about ``dropout_rate`` of all frames); partial nulls blank one joint (three
    channels) for a burst; swap glitches exchange the left and right arm (or a hand and its
    elbow) for a few frames, as trackers do when limbs cross; outliers make one joint jump
    for a frame or two.
    """
    n = len(frames)
    if n == 0:
        return np.zeros(0, dtype=bool)
    white = rng.normal(0.0, jitter_m, frames.shape)
    slow = rng.normal(0.0, jitter_m, frames.shape)
    kernel = np.ones(5) / np.sqrt(5)
    slow = np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, slow)
    frames += np.sqrt(0.6) * white + np.sqrt(0.4) * slow  # total per-axis sd = jitter_m

    mean_burst = max(1.0, dropout_burst_s * rate_hz)
    n_swaps = rng.poisson(swaps_per_min * n / rate_hz / 60.0)
    for _ in range(n_swaps):
        i = int(rng.integers(0, n))
        j = min(n, i + int(rng.integers(2, 9)))
        if rng.random() < 0.6:
            frames[i:j] = np.concatenate([frames[i:j, 6:], frames[i:j, :6]], axis=1)
        else:
            c = 0 if rng.random() < 0.5 else 6
            frames[i:j, c : c + 6] = np.concatenate(
                [frames[i:j, c + 3 : c + 6], frames[i:j, c : c + 3]], axis=1
            )

    # Outliers: one joint jumps 5-15 cm for a frame or two (a limb mistaken for background).
    for _ in range(rng.poisson(outliers_per_min * n / rate_hz / 60.0)):
        i = int(rng.integers(0, n))
        joint = int(rng.integers(0, 4))
        jump = rng.normal(0.0, 1.0, 3)
        jump *= rng.uniform(0.05, 0.15) / max(float(np.linalg.norm(jump)), 1e-9)
        frames[i : i + int(rng.integers(1, 3)), joint * 3 : joint * 3 + 3] += jump

    lost = _bursts(n, dropout_rate, mean_burst, rng)
    partial = _bursts(n, partial_null_rate, max(1.0, mean_burst / 2), rng) & ~lost
    frames[lost] = np.nan
    # Blank one joint per partial run, the same joint through the run.
    idx = np.flatnonzero(partial)
    if len(idx):
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
        for run in runs:
            joint = int(rng.integers(0, 4))
            frames[run, joint * 3 : joint * 3 + 3] = np.nan
    return lost


def _bursts(n: int, rate: float, mean_len: float, rng: np.random.Generator) -> np.ndarray:
    """A mask covering about ``rate`` of ``n`` frames in runs of geometric length."""
    mask = np.zeros(n, dtype=bool)
    if rate <= 0:
        return mask
    target = rate * n
    covered = 0
    while covered < target:
        length = min(int(rng.geometric(1.0 / mean_len)), int(np.ceil(target - covered)))
        start = int(rng.integers(0, max(1, n - length)))
        before = mask[start : start + length].sum()
        mask[start : start + length] = True
        covered += length - before
    return mask
