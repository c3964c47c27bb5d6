"""Retargeting: the demonstrator's 12-channel hand/elbow positions → NAO arm joint angles.

Input frames follow the demonstration format (``shared/spec/demonstration-format.md``): the
left hand, left elbow, right hand, right elbow, metres, in the demonstrator's body frame
(x to the demonstrator's left, y forward, z up, origin between the shoulders); NaN = lost.

Steps, per arm:

1. *Body scale.* Shoulders are not tracked; they are taken at ``(±a, 0, 0)`` (the origin lies
   between them). ``a`` is the value that makes the shoulder-to-elbow distance most constant
   over the stream (the upper arm is rigid), regularised towards an anthropometric prior
   (half the shoulder width ≈ 0.55 × the elbow-to-hand distance) for streams where the arms
   barely move. The arm length is the median upper arm plus the median forearm.
2. *Targets.* The hand target is the NAO shoulder plus the demonstrator's shoulder-to-hand
   vector scaled by ``NAO arm length / demonstrator arm length`` (axes swapped into NAO's torso
   frame: x forward, y left, z up). The elbow target keeps the demonstrator's upper-arm
   direction at NAO's upper-arm length. Hand targets out of NAO's reach are clamped onto the
   reachable shell and counted.
3. *Inverse kinematics.* An analytic solution (elbow direction → shoulder pitch/roll; forearm
   direction in the upper-arm frame → elbow yaw/roll) seeds a few damped-least-squares steps
   on the exact NAO geometry (the 15 mm elbow offset, the hand offset), projected onto the
   joint limits after every step. Joints pinned at a limit are counted.

``retarget_trajectory`` does a whole recorded action (zero-phase smoothing, gaps held);
``StreamRetargeter`` does live teleoperation frame by frame (One-Euro smoothing, warm-started
IK, last pose held through tracking gaps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import cast

import numpy as np
from scipy.signal import butter, filtfilt

from robot_bridge import kinematics as kin

N_CHANNELS = 12
# Column offsets of (hand, elbow) per arm in a 12-channel frame.
_CHANNELS = {1: (0, 3), -1: (6, 9)}
# Demonstrator body frame (x left, y forward, z up) → NAO torso frame (x forward, y left, z up).
_BODY_TO_TORSO = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# Prior for half the shoulder width relative to the elbow-to-hand distance (adult skeleton
# trackers: biacromial breadth ~0.39 m, elbow-to-hand-centre ~0.35 m).
_HALF_SHOULDER_PER_FOREARM = 0.55
_DLS_DAMPING = 0.03
_REACH_REPORT_TOLERANCE_M = 0.01


@dataclass(frozen=True)
class BodyScale:
    """The demonstrator's arm geometry as estimated from a stream (metres)."""

    half_shoulder_width_m: float
    upper_arm_m: float
    forearm_m: float
    n_frames_used: int

    @property
    def arm_length_m(self) -> float:
        return self.upper_arm_m + self.forearm_m

    @property
    def scale_to_nao(self) -> float:
        """Multiply the demonstrator's shoulder-to-hand vectors by this to get NAO's."""
        return kin.NAO_ARM_LENGTH_M / self.arm_length_m

    def shoulder_body_m(self, side: int) -> np.ndarray:
        return np.array([side * self.half_shoulder_width_m, 0.0, 0.0])


# A plausible adult default until a live stream has shown enough frames.
DEFAULT_BODY_SCALE = BodyScale(
    half_shoulder_width_m=0.19, upper_arm_m=0.28, forearm_m=0.35, n_frames_used=0
)


def _arm_points(frames: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    h, e = _CHANNELS[side]
    return frames[:, h : h + 3], frames[:, e : e + 3]


def estimate_body_scale(frames: np.ndarray, *, min_frames: int = 5) -> BodyScale:
    """Estimate shoulder half-width and arm lengths from ``(n, 12)`` frames (NaN allowed).

    Falls back to ``DEFAULT_BODY_SCALE`` when fewer than ``min_frames`` usable frames exist.
    """
    frames = np.asarray(frames, dtype=np.float64).reshape(-1, N_CHANNELS)
    elbows: dict[int, np.ndarray] = {}
    forearms: list[np.ndarray] = []
    for side in (1, -1):
        hand, elbow = _arm_points(frames, side)
        ok = np.isfinite(hand).all(axis=1) & np.isfinite(elbow).all(axis=1)
        elbows[side] = elbow[ok]
        forearms.append(np.linalg.norm(hand[ok] - elbow[ok], axis=1))
    forearm_all = np.concatenate(forearms)
    n_used = int(forearm_all.size)
    if n_used < min_frames:
        return DEFAULT_BODY_SCALE
    forearm_m = float(np.median(forearm_all))
    prior = _HALF_SHOULDER_PER_FOREARM * forearm_m
    candidates = np.linspace(0.3, 0.9, 61) * forearm_m

    # Relative spread (MAD / median) of the shoulder-to-elbow distance for every candidate at
    # once: (candidates, frames) per side.
    costs = 0.02 * ((candidates - prior) / prior) ** 2
    for side, e in elbows.items():
        if len(e) < 2:
            continue
        dx = e[None, :, 0] - side * candidates[:, None]
        length = np.sqrt(dx**2 + e[None, :, 1] ** 2 + e[None, :, 2] ** 2)
        med = np.median(length, axis=1, keepdims=True)
        costs = costs + np.median(np.abs(length - med), axis=1) / np.maximum(med[:, 0], 1e-6)
    a = float(candidates[int(np.argmin(costs))])
    uppers = [
        np.linalg.norm(e - np.array([side * a, 0.0, 0.0]), axis=1) for side, e in elbows.items()
    ]
    upper_m = float(np.median(np.concatenate(uppers)))
    return BodyScale(
        half_shoulder_width_m=a, upper_arm_m=upper_m, forearm_m=forearm_m, n_frames_used=n_used
    )


# --- reach ---------------------------------------------------------------------------------
def _reach_limits_m(arm: kin.ArmGeometry) -> tuple[float, float]:
    """Shoulder-to-hand distance at the elbow's straightest and most bent limits."""
    lo, hi = arm.lower_rad[3], arm.upper_rad[3]
    straight = lo if abs(lo) < abs(hi) else hi
    bent = hi if straight == lo else lo
    dists = []
    for roll in (straight, bent):
        _, hand = kin.arm_forward_kinematics(arm, np.array([0.0, 0.0, 0.0, roll]))
        dists.append(float(np.linalg.norm(hand - arm.shoulder_torso_m)))
    return dists[1], dists[0]


_REACH = {side: _reach_limits_m(arm) for side, arm in ((1, kin.LEFT), (-1, kin.RIGHT))}


@dataclass(frozen=True)
class ArmTargets:
    """IK targets for one arm in NAO's torso frame (metres), ``(n, 3)`` each."""

    hand_m: np.ndarray
    elbow_m: np.ndarray
    hand_unclamped_m: np.ndarray
    reach_clamped: np.ndarray  # bool (n,)


def arm_targets(frames: np.ndarray, scale: BodyScale, side: int) -> ArmTargets:
    """Hand/elbow targets for NAO's ``side`` arm from the demonstrator's (finite) frames."""
    arm = kin.LEFT if side > 0 else kin.RIGHT
    hand, elbow = _arm_points(np.asarray(frames, dtype=np.float64).reshape(-1, N_CHANNELS), side)
    shoulder = scale.shoulder_body_m(side)
    to_hand = (hand - shoulder) @ _BODY_TO_TORSO.T * scale.scale_to_nao
    to_elbow = (elbow - shoulder) @ _BODY_TO_TORSO.T
    norm_e = np.linalg.norm(to_elbow, axis=1, keepdims=True)
    # A degenerate elbow (at the shoulder) carries no direction: point the upper arm down.
    down = np.array([0.0, 0.0, -1.0])
    dir_e = np.where(norm_e > 1e-6, to_elbow / np.maximum(norm_e, 1e-9), down)
    elbow_t = arm.shoulder_torso_m + dir_e * kin.NAO_UPPER_ARM_M
    r_min, r_max = _REACH[side]
    dist = np.linalg.norm(to_hand, axis=1)
    clamped_dist = np.clip(dist, r_min * 1.01, r_max * 0.995)
    # Hairline clamps (a straight human arm lands exactly on NAO's reach) are not reported.
    clamped = np.abs(clamped_dist - dist) > _REACH_REPORT_TOLERANCE_M
    safe = np.where(dist > 1e-9, dist, 1.0)
    to_hand_c = np.where(
        dist[:, None] > 1e-9,
        to_hand * (clamped_dist / safe)[:, None],
        dir_e * clamped_dist[:, None],
    )
    return ArmTargets(
        hand_m=arm.shoulder_torso_m + to_hand_c,
        elbow_m=elbow_t,
        hand_unclamped_m=arm.shoulder_torso_m + to_hand,
        reach_clamped=clamped,
    )


# --- inverse kinematics --------------------------------------------------------------------
def _analytic_seed(
    arm: kin.ArmGeometry, targets: ArmTargets, fallback_yaw_rad: float
) -> np.ndarray:
    """Closed-form seed; elbow yaw is ill-defined on a straight arm, so it is carried over."""
    d = targets.elbow_m - arm.shoulder_torso_m
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    roll = np.arcsin(np.clip(d[:, 1], -1.0, 1.0))
    pitch = np.arctan2(-d[:, 2], d[:, 0])
    # Forearm direction in the upper-arm frame: R_shoulder^T (hand - elbow).
    f = targets.hand_m - targets.elbow_m
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    # R = Ry(pitch) Rz(roll); rows of R^T are its columns.
    x_axis = np.stack([cp * cr, sr, -sp * cr], axis=1)
    y_axis = np.stack([-cp * sr, cr, sp * sr], axis=1)
    z_axis = np.stack([sp, np.zeros_like(sp), cp], axis=1)
    v = np.stack([(f * x_axis).sum(1), (f * y_axis).sum(1), (f * z_axis).sum(1)], axis=1)
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
    bend = np.arccos(np.clip(v[:, 0], -1.0, 1.0))
    elbow_roll = arm.side * -1.0 * bend  # left: negative roll bends; right: positive
    yaw = np.arctan2(-arm.side * v[:, 2], -arm.side * v[:, 1])
    # Below ~10° of bend the yaw only spins the forearm about itself: it is interpolated from
    # the neighbouring well-defined frames; over time it is unwrapped so it does not flip by 2π.
    defined = bend > math.radians(20.0)
    idx = np.flatnonzero(defined)
    if idx.size == 0:
        out_yaw = np.full_like(yaw, fallback_yaw_rad)
    else:
        unwrapped = np.unwrap(yaw[idx])
        # Keep the unwrapped branch nearest the joint's range (centred on zero).
        unwrapped -= 2 * np.pi * np.round(np.median(unwrapped) / (2 * np.pi))
        out_yaw = np.interp(np.arange(len(yaw)), idx, unwrapped)
        # Where unwrapping drifted outside the joint range, the wrapped angle may be inside it.
        lo, hi = arm.lower_rad[2], arm.upper_rad[2]
        wrapped = np.angle(np.exp(1j * out_yaw))
        outside = (out_yaw < lo) | (out_yaw > hi)
        out_yaw = np.where(outside & (wrapped >= lo) & (wrapped <= hi), wrapped, out_yaw)
    q = np.stack([pitch, roll, out_yaw, elbow_roll], axis=1)
    return np.clip(q, arm.lower_rad, arm.upper_rad)


def _damped_pinv(jac: np.ndarray, damping: float) -> np.ndarray:
    """Damped pseudo-inverse of ``(n, m, k)`` Jacobians: ``Jᵀ (J Jᵀ + λ² I)⁻¹``."""
    jt = np.transpose(jac, (0, 2, 1))
    m = jac.shape[1]
    return jt @ np.linalg.inv(jac @ jt + damping**2 * np.eye(m))


def _priority_step(
    jac_hand: np.ndarray, r_hand: np.ndarray, jac_elbow: np.ndarray, r_elbow: np.ndarray
) -> np.ndarray:
    """Task-priority step: reach the hand target; use the leftover freedom (the arm's swivel
    about the shoulder-hand line) to follow the elbow target."""
    pinv_h = _damped_pinv(jac_hand, _DLS_DAMPING)
    dq1 = (pinv_h @ r_hand[:, :, None])[:, :, 0]
    null = np.eye(jac_hand.shape[2]) - pinv_h @ jac_hand
    je_n = jac_elbow @ null
    resid = r_elbow - (jac_elbow @ dq1[:, :, None])[:, :, 0]
    dq2 = (null @ _damped_pinv(je_n, 5 * _DLS_DAMPING) @ resid[:, :, None])[:, :, 0]
    return dq1 + dq2


def solve_arm_ik(
    arm: kin.ArmGeometry,
    targets: ArmTargets,
    *,
    q_seed_rad: np.ndarray | None = None,
    iterations: int = 12,
    fallback_yaw_rad: float | None = None,
) -> np.ndarray:
    """Joint angles ``(n, 4)`` (ShoulderPitch, ShoulderRoll, ElbowYaw, ElbowRoll), within limits.

    ``q_seed_rad`` (``(n, 4)``) replaces the analytic seed (live streams warm-start from the
    previous solution).
    """
    n = len(targets.hand_m)
    lo, hi = arm.lower_rad, arm.upper_rad
    if fallback_yaw_rad is None:
        fallback_yaw_rad = float(kin.REST_POSITIONS_RAD[arm.joint_slice][2])
    q = (
        np.clip(np.asarray(q_seed_rad, dtype=np.float64), lo, hi)
        if q_seed_rad is not None
        else _analytic_seed(arm, targets, fallback_yaw_rad)
    )
    if n == 0:
        return q
    tol = 1e-6
    for _ in range(iterations):
        elbow, hand, jac_e, jac_h = kin.arm_jacobians(arm, q)
        r_h = targets.hand_m - hand
        r_e = targets.elbow_m - elbow
        step = _priority_step(jac_h, r_h, jac_e, r_e)
        # Active set: a joint on its limit that the step pushes outward is frozen and the step
        # re-solved, so the other joints take up the motion instead of stalling.
        frozen = ((q <= lo + tol) & (step < 0)) | ((q >= hi - tol) & (step > 0))
        if frozen.any():
            rows = frozen.any(axis=1)
            keep = ~frozen[rows][:, None, :]
            step[rows] = _priority_step(
                jac_h[rows] * keep, r_h[rows], jac_e[rows] * keep, r_e[rows]
            )
        q = np.clip(q + step, lo, hi)
    return q


@dataclass
class RetargetReport:
    """What happened to a trajectory on its way to joint angles."""

    n_frames: int = 0
    n_lost_frames: int = 0  # frames with any arm lost: that arm held its last pose
    n_reach_clamped: int = 0  # arm-frames whose hand target was outside NAO's reach
    n_joint_limited: int = 0  # arm-frames where a joint ended on its limit
    hand_error_median_m: float = float("nan")
    hand_error_p95_m: float = float("nan")
    scale: BodyScale = field(default_factory=lambda: DEFAULT_BODY_SCALE)


def hand_errors_m(
    arm: kin.ArmGeometry, q_rad: np.ndarray, targets: ArmTargets, *, clamped_targets: bool = False
) -> np.ndarray:
    """Distance between the IK hand and the scaled target (the unclamped one by default)."""
    _, hand = kin.arm_forward_kinematics(arm, q_rad)
    ref = targets.hand_m if clamped_targets else targets.hand_unclamped_m
    return np.linalg.norm(hand - ref, axis=1)


def _at_limit(arm: kin.ArmGeometry, q: np.ndarray) -> np.ndarray:
    tol = 1e-4
    # q is (n, joints), so any(axis=1) is an array (numpy's stubs also allow a scalar).
    return cast(np.ndarray, ((q <= arm.lower_rad + tol) | (q >= arm.upper_rad - tol)).any(axis=1))


def _repair_jumps(
    arm: kin.ArmGeometry, targets: ArmTargets, q: np.ndarray, *, max_step_rad: float = 0.6
) -> np.ndarray:
    """Re-solve frames whose joints jump from the previous frame (an IK branch switch) seeded
    from that previous frame; keep the re-solve when it reaches the hand about as well."""
    q = q.copy()
    for i in range(1, len(q)):
        if np.abs(q[i] - q[i - 1]).max() <= max_step_rad:
            continue
        one = ArmTargets(
            targets.hand_m[i : i + 1], targets.elbow_m[i : i + 1],
            targets.hand_unclamped_m[i : i + 1], targets.reach_clamped[i : i + 1],
        )  # fmt: skip
        warm = solve_arm_ik(arm, one, q_seed_rad=q[i - 1 : i], iterations=10)
        err_old = hand_errors_m(arm, q[i : i + 1], one, clamped_targets=True)[0]
        err_new = hand_errors_m(arm, warm, one, clamped_targets=True)[0]
        if err_new <= err_old + 0.02:
            q[i] = warm[0]
    return q


def _smooth_zero_phase(x: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase low-pass (no lag: a recorded action is known in full)."""
    if cutoff_hz >= rate_hz / 2 or len(x) < 16:
        return x
    b, a = butter(2, cutoff_hz / (rate_hz / 2))
    return filtfilt(b, a, x, axis=0, padlen=min(len(x) - 1, 9))


def lead_in_pose_rad(
    frames: np.ndarray,
    *,
    scale: BodyScale,
    iterations: int = 4,
    rest_positions_rad: np.ndarray = kin.REST_POSITIONS_RAD,
) -> np.ndarray | None:
    """Where an action's motion starts, in a few ms: each arm's first tracked frame, a few IK
    steps from the analytic seed, no smoothing. The robot heads there while the whole action
    is retargeted (whose first pose it approximates). ``None`` if no arm is ever tracked."""
    frames = np.asarray(frames, dtype=np.float64).reshape(-1, N_CHANNELS)
    q = rest_positions_rad.copy()
    tracked = False
    for side, arm in ((1, kin.LEFT), (-1, kin.RIGHT)):
        h, e = _CHANNELS[side]
        cols = np.r_[h : h + 3, e : e + 3]
        ok = np.flatnonzero(np.isfinite(frames[:, cols]).all(axis=1))
        if not ok.size:
            continue
        targets = arm_targets(frames[ok[0] : ok[0] + 1], scale, side)
        q[arm.joint_slice.start : arm.joint_slice.start + 4] = solve_arm_ik(
            arm, targets, iterations=iterations
        )[0]
        tracked = True
    return q if tracked else None


def retarget_trajectory(
    frames: np.ndarray,
    *,
    rate_hz: float,
    scale: BodyScale | None = None,
    smoothing_cutoff_hz: float = 4.0,
    rest_positions_rad: np.ndarray = kin.REST_POSITIONS_RAD,
) -> tuple[np.ndarray, RetargetReport]:
    """Joint trajectory ``(n, N_JOINTS)`` (radians, ``kin.JOINT_NAMES`` order) for recorded frames.

    Lost samples (NaN) are skipped: the arm holds its last tracked pose (its first tracked pose
    before tracking starts; the rest pose if it is never tracked). Head and wrists hold rest.
    """
    frames = np.asarray(frames, dtype=np.float64).reshape(-1, N_CHANNELS)
    n = len(frames)
    scale = scale or estimate_body_scale(frames)
    report = RetargetReport(n_frames=n, scale=scale)
    q_out = np.tile(rest_positions_rad, (n, 1))
    if n == 0:
        return q_out, report
    lost_any = np.zeros(n, dtype=bool)
    errors: list[np.ndarray] = []
    for side, arm in ((1, kin.LEFT), (-1, kin.RIGHT)):
        h, e = _CHANNELS[side]
        cols = np.r_[h : h + 3, e : e + 3]
        arm_frames = frames[:, cols]
        ok = np.isfinite(arm_frames).all(axis=1)
        lost_any |= ~ok
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        # Hold through gaps: forward-fill, back-fill the leading gap.
        fill = np.maximum.accumulate(np.where(ok, np.arange(n), -1))
        fill[fill < 0] = idx[0]
        filled = arm_frames[fill]
        smoothed = _smooth_zero_phase(filled, rate_hz, smoothing_cutoff_hz)
        # The smoothing must not leak motion into a gap: a lost frame holds exactly.
        smoothed = smoothed[np.where(ok, np.arange(n), fill)]
        full = np.full((n, N_CHANNELS), np.nan)
        full[:, cols] = smoothed
        targets = arm_targets(full, scale, side)
        q = _repair_jumps(arm, targets, solve_arm_ik(arm, targets))
        q_out[:, arm.joint_slice.start : arm.joint_slice.start + 4] = q
        report.n_reach_clamped += int(targets.reach_clamped[ok].sum())
        report.n_joint_limited += int(_at_limit(arm, q)[ok].sum())
        # Error is measured against the raw (unsmoothed) scaled target of tracked frames.
        raw = np.full((n, N_CHANNELS), np.nan)
        raw[:, cols] = arm_frames
        raw_t = arm_targets(raw[ok], scale, side)
        errors.append(hand_errors_m(arm, q[ok], raw_t))
    report.n_lost_frames = int(lost_any.sum())
    if errors:
        err = np.concatenate(errors)
        report.hand_error_median_m = float(np.median(err))
        report.hand_error_p95_m = float(np.percentile(err, 95))
    return q_out, report


class OneEuroFilter:
    """One-Euro filter (Casiez et al., CHI 2012) per channel: smooths jitter at low speed,
    follows fast motion with little lag. Times in seconds; values any unit."""

    def __init__(
        self, *, min_cutoff_hz: float = 1.0, beta: float = 3.0, d_cutoff_hz: float = 1.0
    ) -> None:
        self.min_cutoff_hz = min_cutoff_hz
        self.beta = beta
        self.d_cutoff_hz = d_cutoff_hz
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._t_s: float | None = None

    @staticmethod
    def _alpha(cutoff_hz: np.ndarray | float, dt_s: float) -> np.ndarray | float:
        tau = 1.0 / (2 * math.pi * cutoff_hz)
        return 1.0 / (1.0 + tau / dt_s)

    def reset(self) -> None:
        self._x = self._dx = self._t_s = None

    def __call__(self, x: np.ndarray, *, t_s: float) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self._x is None or self._t_s is None or self._dx is None:
            self._x, self._dx, self._t_s = x.copy(), np.zeros_like(x), t_s
            return x.copy()
        dt = t_s - self._t_s
        if dt <= 0:
            return self._x.copy()
        dx = (x - self._x) / dt
        a_d = self._alpha(self.d_cutoff_hz, dt)
        self._dx = a_d * dx + (1 - a_d) * self._dx
        cutoff = self.min_cutoff_hz + self.beta * np.abs(self._dx)
        a = self._alpha(cutoff, dt)
        self._x = a * x + (1 - a) * self._x
        self._t_s = t_s
        return self._x.copy()


@dataclass
class StreamResult:
    """One live frame's outcome."""

    positions_rad: np.ndarray  # (N_JOINTS,), the full joint target (held arms unchanged)
    arms_tracked: tuple[bool, bool]  # (left, right) this frame
    reach_clamped: bool
    joint_limited: bool


class StreamRetargeter:
    """Live teleoperation retargeting, frame by frame.

    Per arm: lost samples hold the last pose; tracked ones pass a One-Euro filter (in the
    body frame, metres) and a warm-started IK. The body scale is re-estimated from the
    frames seen so far (every ``rescale_every`` frames, over the last ``scale_window``).
    """

    def __init__(
        self,
        *,
        scale: BodyScale | None = None,
        # Tuned on the MSR gestures at 20 Hz (benchmarks/bench_bridge.py): at rest ~25% less
        # jitter, in fast motion ~3 mm more deviation than the raw frames (a slower filter,
        # e.g. 1.2 Hz / beta 4, lags fast waves by centimetres).
        min_cutoff_hz: float = 4.0,
        beta: float = 30.0,
        rescale_every: int = 40,
        scale_window: int = 400,
        rest_positions_rad: np.ndarray = kin.REST_POSITIONS_RAD,
    ) -> None:
        self._fixed_scale = scale
        self.scale = scale or DEFAULT_BODY_SCALE
        self._filters = {
            side: OneEuroFilter(min_cutoff_hz=min_cutoff_hz, beta=beta) for side in (1, -1)
        }
        self._q = np.array(rest_positions_rad, dtype=np.float64)
        self._seeded = {1: False, -1: False}
        self._history: list[np.ndarray] = []
        self._rescale_every = rescale_every
        self._scale_window = scale_window
        # The last frame after smoothing (NaN where an arm was lost), for views and benchmarks.
        self.last_filtered_frame = np.full(N_CHANNELS, np.nan)

    @property
    def positions_rad(self) -> np.ndarray:
        return self._q.copy()

    def reset(self) -> None:
        for f in self._filters.values():
            f.reset()
        self._seeded = {1: False, -1: False}

    def _maybe_rescale(self, frame: np.ndarray) -> None:
        if self._fixed_scale is not None:
            return
        self._history.append(frame)
        if len(self._history) > self._scale_window:
            del self._history[: len(self._history) - self._scale_window]
        if len(self._history) % self._rescale_every == 1 or len(self._history) <= 5:
            self.scale = estimate_body_scale(np.array(self._history))

    def update(self, frame: np.ndarray, *, t_s: float) -> StreamResult:
        frame = np.asarray(frame, dtype=np.float64).reshape(N_CHANNELS)
        self._maybe_rescale(frame)
        self.last_filtered_frame = np.full(N_CHANNELS, np.nan)
        tracked: dict[int, bool] = {}
        clamped = limited = False
        for side, arm in ((1, kin.LEFT), (-1, kin.RIGHT)):
            h, e = _CHANNELS[side]
            cols = np.r_[h : h + 3, e : e + 3]
            vals = frame[cols]
            tracked[side] = bool(np.isfinite(vals).all())
            if not tracked[side]:
                continue  # hold: keep the last joint target, the filter state waits
            smoothed = self._filters[side](vals, t_s=t_s)
            self.last_filtered_frame[cols] = smoothed
            full = np.full(N_CHANNELS, np.nan)
            full[cols] = smoothed
            targets = arm_targets(full[None, :], self.scale, side)
            sl = slice(arm.joint_slice.start, arm.joint_slice.start + 4)
            seed = self._q[sl][None, :] if self._seeded[side] else None
            q = solve_arm_ik(
                arm, targets, q_seed_rad=seed, iterations=6 if seed is not None else 12,
                fallback_yaw_rad=float(self._q[sl][2]),
            )  # fmt: skip
            self._seeded[side] = True
            self._q[sl] = q[0]
            clamped |= bool(targets.reach_clamped[0])
            limited |= bool(_at_limit(arm, q)[0])
        return StreamResult(
            positions_rad=self._q.copy(),
            arms_tracked=(tracked[1], tracked[-1]),
            reach_clamped=clamped,
            joint_limited=limited,
        )
