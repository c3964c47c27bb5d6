"""Segmenting a trial into robot actions (paper §IV-B, Fig. 2).

Per trial:

1. lost joint frames are interpolated linearly in time (never zero-filled);
2. the robot joints are smoothed with a Savitzky-Golay filter and the gestural activity
   ``g_k = ||d/dt smoothed j_R||`` is taken (one scalar per frame, joint units per second);
3. ``g_k`` is thresholded into a motion mask; small gaps are closed by binary dilation then
   erosion, and motion bursts shorter than ``min_gesture_s`` are dropped;
4. robot voice activity is the union of the phrase spans (recogniser fragments of one
   utterance joined first, never across a console button pressed for the second one);
5. the two masks are OR'ed; every positive region is an action, split between phrases so
   that at most one continuous phrase lies in each action (at the calmest frame between
   them with the arms near rest, where posture is tracked: not at a gesture's held peak).

Threshold (``activity_threshold``): an explicit value in joint units per second, or ``None`` to
adapt to the data. The adaptive rule is scale-free: the noise level of ``g`` is estimated from
the residual of the smoothing (robust MAD, propagated through the derivative filter), and
the threshold is the larger of ``noise_factor`` times that level and the Otsu cut of
``log g`` (rest and motion are two modes of the log speed whatever the unit or body size),
both over the frames the tracker measured (not across its gaps, :func:`_measured_frames`).
The ``paper`` preset uses the Otsu cut of ``g`` itself.

Held poses count as activity too: frames whose smoothed posture lies farther from rest than a
posture threshold fitted like the speed one. Rest is the session's median still posture, or,
where the wizard's arms settle elsewhere during the session (``moving_rest``), the rest
around each frame, followed with one-sided windows (:func:`calibrate_sessions`).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypedDict

import numba
import numpy as np
from scipy.ndimage import binary_closing, binary_dilation, correlate1d, label
from scipy.signal import savgol_coeffs

from backend.demonstrations.bundle import N_CHANNELS as N_JOINT_CHANNELS
from backend.demonstrations.bundle import Phrase
from backend.learning.params import check_choice
from backend.learning.recordings import (
    Action,
    TrialRecording,
    button_presses_s,
    joined_phrase,
    pressed_for,
)

TRIAL_REST_S = 2.0
"""Still time (s) from which a trial's own rest posture is measured (``moving_rest``)."""
MOVING_REST_RATIO = 1.0
"""A session's rest moves when its trials' rests lie farther from the session's (median) than
its still frames from their trial's rest (median): the jitter a steady rest has anyway. The
simulator's sessions, one rest each, measure 0.13-0.48 (the 56 of ``clustering_sweep.py``:
none moves); arms settled 3 cm (sd per axis) elsewhere at each trial 2.5-4.0, at random
moments 0.6-4.6, 1.5 cm 0.55-2.6 (``backend.simulation.settle_arms``)."""
REST_WINDOW_S = 5.0
"""Half-width (s) of the window over which a moving rest is followed: longer than a held
pose (an emotion display, 1-3 s), so the still frames in it are mostly rest."""


@dataclass(frozen=True)
class SegmentationParams:
    """Knobs of :func:`segment_trial`. Times in seconds, the threshold in joint units per second."""

    smooth_window_s: float = 0.35
    smooth_polyorder: int = 2
    activity_threshold: float | None = None
    threshold_rule: str = "log_otsu"  # "log_otsu" (default) or "otsu" (paper preset)
    noise_factor: float = 4.0
    gap_s: float = 0.4
    min_gesture_s: float = 0.3
    min_action_s: float = 0.2
    # Held poses: also count frames whose posture is far from the rest posture.
    use_posture: bool = True
    posture_threshold: float | None = None
    # Follow the rest posture where it moves within a session (people settle their hands a
    # few cm elsewhere from time to time): see calibrate_sessions.
    moving_rest: bool = True
    # Recogniser fragments closer than this may be one continuous phrase (intra-utterance pause).
    phrase_merge_gap_s: float = 0.25
    # "gap": every such run is one phrase; "typical": only where the joined text is at least as
    # typical of the corpus's utterances as its parts (see merge_phrases; the pipeline's rule).
    phrase_join: str = "typical"
    # Motion with no phrase shorter than this is a stray movement (fidget), not an action.
    min_silent_action_s: float = 1.0

    def __post_init__(self) -> None:
        check_choice("threshold_rule", self.threshold_rule, ("log_otsu", "otsu"))
        check_choice("phrase_join", self.phrase_join, ("gap", "typical"))


@dataclass(frozen=True)
class SessionCalibration:
    """Per-session constants of the segmentation, fitted on all its trials (see :func:`calibrate_sessions`).

    ``activity_threshold`` in joint units per second; ``rest_posture`` ``(12,)`` in joint units;
    ``posture_threshold`` (distance from rest, joint units) or ``None`` when posture is unused.
    Where the session's rest moves (``moving_rest``), ``rest_track`` holds per trial index the
    rest around each frame ``(n, 12)`` and ``trial_rest`` each trial's own rest ``(12,)``;
    both are empty where it stays put.
    """

    activity_threshold: float
    noise_level: float
    rest_posture: np.ndarray | None = None
    posture_threshold: float | None = None
    trial_rest: dict[int, np.ndarray] = field(default_factory=dict)
    rest_track: dict[int, np.ndarray] = field(default_factory=dict)

    def rest_frames(self, trial_index: int, n_frames: int) -> np.ndarray | None:
        """The rest posture of trial ``trial_index`` per frame ``(n_frames, 12)``, or the
        session's ``(12,)`` where the rest stays put."""
        track = self.rest_track.get(trial_index)
        return track if track is not None and len(track) == n_frames else self.rest_posture


@dataclass
class SegmentationTrace:
    """The intermediate signals of one trial's segmentation, for plots like the paper's Fig. 2."""

    times_s: np.ndarray
    joints: np.ndarray
    activity: np.ndarray
    threshold: float
    noise_level: float
    excursion: np.ndarray
    posture_threshold: float | None
    motion_mask: np.ndarray
    voice_mask: np.ndarray
    action_mask: np.ndarray
    spans_s: list[tuple[float, float]] = field(default_factory=list)
    phrases: list[Phrase | None] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- signals


def interpolate_lost(frames: np.ndarray) -> tuple[np.ndarray, bool]:
    """Fill NaN samples by linear interpolation in time per channel (edges hold the nearest value).

    Returns the filled frames and whether any sample was tracked at all (``False``: the caller
    has no joints for this trial). A channel lost for the whole trial takes the same axis of
    the sibling joint (hand <-> elbow of the same arm), else the mean of that axis over the
    other joints: the nearest physical guess, never a zero.
    """
    frames = np.asarray(frames, dtype=np.float64)
    out = frames.copy()
    n = len(frames)
    if n == 0 or not np.isfinite(frames).any():
        return out, False
    idx = np.arange(n)
    for c in range(frames.shape[1]):
        ok = np.isfinite(frames[:, c])
        if ok.any() and not ok.all():
            out[:, c] = np.interp(idx, idx[ok], frames[ok, c])
    dead = ~np.isfinite(out).all(axis=0)
    for col in np.flatnonzero(dead):
        sibling = col + 3 if (col // 3) % 2 == 0 else col - 3
        same_axis = [k for k in range(col % 3, out.shape[1], 3) if not dead[k]]
        if 0 <= sibling < out.shape[1] and not dead[sibling]:
            out[:, col] = out[:, sibling]
        elif same_axis:
            out[:, col] = out[:, same_axis].mean(axis=1)
        else:
            out[:, col] = np.nanmean(out[:, ~dead])
    return out, True


class _FilterKw(TypedDict):
    """The smoothing keywords shared by :func:`gestural_activity`, :func:`_smooth` and
    :func:`activity_noise_level`."""

    rate_hz: float
    window_s: float
    polyorder: int


def _window_frames(window_s: float, rate_hz: float, polyorder: int, n: int) -> int:
    w = max(round(window_s * rate_hz), polyorder + 1)
    w += 1 - w % 2  # odd
    return w if w <= n else (n if n % 2 else n - 1)


@functools.lru_cache(maxsize=256)
def _savgol_operator(
    window: int, polyorder: int, deriv: int, delta: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky-Golay filtering as three fixed linear maps: (interior taps, left edge, right edge).

    The same filter as ``scipy.signal.savgol_filter(..., mode="interp")``: the interior is the
    least-squares polynomial's value (or derivative) at each window's centre; the first and last
    ``window // 2`` frames take the polynomial fitted to the first/last ``window`` frames. Both
    are linear in the samples, so they are built once per (window, order, derivative, step) and
    cached: scipy rebuilds them on every call, which was most of a live suggestion's filtering.
    """
    taps = savgol_coeffs(window, polyorder, deriv=deriv, delta=delta, use="dot")
    half = window // 2
    t = np.arange(window, dtype=np.float64) - half  # centred, for a well-conditioned fit
    fit = np.linalg.pinv(np.vander(t, polyorder + 1, increasing=True))  # samples -> coefficients
    powers = np.arange(polyorder + 1)
    # d^deriv/dt^deriv of t^k is k!/(k-deriv)! t^(k-deriv)
    scale = np.array(
        [np.prod(np.arange(k - deriv + 1, k + 1)) if k >= deriv else 0.0 for k in powers]
    )

    def at(pos: np.ndarray) -> np.ndarray:
        rows = scale * pos[:, None] ** np.maximum(powers - deriv, 0)
        return rows @ fit / delta**deriv

    maps = (taps, at(t[:half]), at(t[window - half :]))
    for m in maps:
        m.flags.writeable = False  # shared by every caller through the cache
    return maps


def savgol(
    x: np.ndarray, *, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0
) -> np.ndarray:
    """Savitzky-Golay filter along axis 0 (``mode="interp"``); needs ``polyorder < window <= len(x)``."""
    taps, left, right = _savgol_operator(window, polyorder, deriv, float(delta))
    out = correlate1d(np.asarray(x, dtype=np.float64), taps, axis=0, mode="constant")
    half = window // 2
    if half:
        out[:half] = np.tensordot(left, x[:window], axes=1)
        out[-half:] = np.tensordot(right, x[-window:], axes=1)
    return out


def gestural_activity(
    joints: np.ndarray, *, rate_hz: float, window_s: float = 0.35, polyorder: int = 2
) -> np.ndarray:
    """g = L2 norm of the time derivative of the Savitzky-Golay smoothed joints (units/s), per frame."""
    n = len(joints)
    if n < 2:
        return np.zeros(n)
    w = _window_frames(window_s, rate_hz, polyorder, n)
    if w <= polyorder:
        deriv = np.gradient(joints, axis=0) * rate_hz
    else:
        deriv = savgol(joints, window=w, polyorder=polyorder, deriv=1, delta=1.0 / rate_hz)
    return np.linalg.norm(deriv, axis=1)


def activity_noise_level(
    joints: np.ndarray,
    *,
    rate_hz: float,
    window_s: float = 0.35,
    polyorder: int = 2,
    measured: np.ndarray | None = None,
) -> float:
    """Typical g of pure tracker noise: residual MAD propagated through the derivative filter.

    ``measured``: the frames to take the residual on (default all); interpolated ones have
    none, and would read the noise low.

    With white noise of std sigma per channel, the smoothing residual has std
    ``sigma * ||delta - s||`` and the derivative ``sigma * ||h||`` (s, h: the smoothing and
    derivative filters), so the noise speed norm over the channels is
    ``||h|| / ||delta - s|| * sqrt(sum_c residual_std_c^2)``.
    """
    n = len(joints)
    w = _window_frames(window_s, rate_hz, polyorder, n)
    if n < 5 or w <= polyorder:
        return 0.0
    smooth = savgol_coeffs(w, polyorder)
    deriv = savgol_coeffs(w, polyorder, deriv=1, delta=1.0 / rate_hz)
    resid_filter = -smooth.copy()
    resid_filter[w // 2] += 1.0
    resid = joints - savgol(joints, window=w, polyorder=polyorder)
    if measured is not None and measured.sum() >= 5:
        resid = resid[measured]
    mad = np.median(np.abs(resid - np.median(resid, axis=0)), axis=0) * 1.4826
    return float(np.linalg.norm(deriv) / np.linalg.norm(resid_filter) * np.sqrt(np.sum(mad**2)))


def otsu_threshold(values: np.ndarray, *, bins: int = 256) -> float:
    """Otsu's cut of a 1-D sample: the split maximising the between-class variance."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) < 2 or v.min() == v.max():
        return float(v.max()) if len(v) else 0.0
    hist, edges = np.histogram(v, bins=bins)
    centers = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centers)
    mt = m0[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m0 * w0[-1]) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    k = int(np.argmax(between[:-1]))
    return float(edges[k + 1])


def adaptive_threshold(
    activity: np.ndarray, noise_level: float, params: SegmentationParams
) -> float:
    """The motion threshold for ``activity`` (see the module docstring)."""
    if params.activity_threshold is not None:
        return float(params.activity_threshold)
    a = activity[np.isfinite(activity)]
    if len(a) == 0:
        return np.inf
    if params.threshold_rule == "otsu":
        return otsu_threshold(a)
    floor = params.noise_factor * noise_level
    pos = a[a > 0]
    if len(pos) < 2:
        return max(floor, np.finfo(float).tiny)
    cut = float(np.exp(otsu_threshold(np.log(pos))))
    return max(cut, floor)


# --------------------------------------------------------------------------- segmentation


def _mask_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    lab, n = label(mask)
    if n == 0:
        return []
    out = []
    for k in range(1, n + 1):
        idx = np.flatnonzero(lab == k)
        out.append((int(idx[0]), int(idx[-1]) + 1))
    return out


def usable_phrases(trial: TrialRecording, warnings: list[str]) -> list[Phrase]:
    """The trial's robot phrases in time order, empty ones dropped with a warning naming them."""
    phrases = []
    for p in sorted(trial.robot_phrases, key=lambda p: p.start):
        if not p.text.strip():
            warnings.append(
                f"trial {trial.session_id}#{trial.trial_index}: empty robot phrase at {p.start:.2f} s ignored"
            )
            continue
        phrases.append(p)
    return phrases


def phrase_runs(
    phrases: Sequence[Phrase], *, max_gap_s: float, presses_s: Sequence[float] = ()
) -> list[list[Phrase]]:
    """Maximal runs of phrases, each starting less than ``max_gap_s`` after the previous ends.

    A phrase a console button was pressed for (``presses_s``, see
    :func:`~backend.learning.recordings.pressed_for`) before it began starts a run of its
    own: the wizard marked it as a new action (an S^D re-delivered, then the prompt said
    straight after). A press once the phrase was under way may be for the utterance going on
    (a recogniser split of it), so it cuts nothing.
    """
    ordered = sorted(phrases, key=lambda p: p.start)
    starts = [p.start for p in ordered]
    pressed = {k for t in presses_s if (k := pressed_for(t, starts)) is not None and t <= starts[k]}
    runs: list[list[Phrase]] = []
    for k, p in enumerate(ordered):
        if runs and k not in pressed and p.start - max(q.end for q in runs[-1]) < max_gap_s:
            runs[-1].append(p)
        else:
            runs.append([p])
    return runs


# Typicality ties (an exact repeat on both sides of the comparison) join, as the gap rule does.
_TYPICALITY_TIE = 1e-6


def merge_phrases(
    phrases: Sequence[Phrase],
    *,
    max_gap_s: float,
    typicality: Callable[[str], float] | None = None,
    presses_s: Sequence[float] = (),
) -> list[Phrase]:
    """Join recogniser fragments separated by less than ``max_gap_s`` into one continuous phrase.

    Without ``typicality`` every such run is one phrase: a pause that short is mid-utterance.
    With it (``typicality(text)``: how like the corpus's complete utterances a text is, e.g.
    the best cosine similarity to the phrases said in isolation), a run is joined best-first,
    one adjacent pair at a time, only while the joined text is at least as typical as its less
    typical part. Two complete utterances said back to back (an S^D, then its prompt) are each
    typical and their concatenation is not; a fragment ("put your hand") is not, and the
    sentence it was cut from is.
    """
    out: list[Phrase] = []
    for run in phrase_runs(phrases, max_gap_s=max_gap_s, presses_s=presses_s):
        if typicality is None:
            out.append(joined_phrase(run) if len(run) > 1 else run[0])
            continue
        units = [[p] for p in run]
        while len(units) > 1:
            gains = [
                typicality(joined_phrase(u + v).text)
                - min(typicality(joined_phrase(u).text), typicality(joined_phrase(v).text))
                for u, v in itertools.pairwise(units)
            ]
            k = int(np.argmax(gains))
            if gains[k] < -_TYPICALITY_TIE:
                break
            units[k : k + 2] = [units[k] + units[k + 1]]
        out.extend(joined_phrase(u) if len(u) > 1 else u[0] for u in units)
    return out


def trace_trial(
    trial: TrialRecording,
    *,
    params: SegmentationParams | None = None,
    calibration: SessionCalibration | None = None,
    phrases: Sequence[Phrase] | None = None,
) -> SegmentationTrace:
    """Run the segmentation of one trial and return every intermediate signal.

    ``calibration`` holds the session's fitted thresholds and rest posture (the pipeline
    passes them); without it they are fitted on this trial alone. ``phrases`` are the trial's
    robot phrases already cleaned and joined (the pipeline joins fragments against the whole
    corpus, see :func:`merge_phrases`); without them this trial's phrases are cleaned here and
    fragments joined by the gap alone.
    """
    params = params or SegmentationParams()
    name = f"trial {trial.session_id}#{trial.trial_index}"
    warnings: list[str] = []
    rate = trial.robot_rate_hz
    joints, has_joints = interpolate_lost(trial.robot_joints)
    n = len(joints)
    times = trial.robot_t0_s + np.arange(n) / rate
    if n and not has_joints:
        warnings.append(f"{name}: robot joints lost for the whole trial; actions from speech only")
    elif n and np.isnan(trial.robot_joints).any():
        lost = float(np.isnan(trial.robot_joints).any(axis=1).mean())
        if lost > 0.5:
            warnings.append(f"{name}: {lost:.0%} of robot joint frames lost (interpolated)")
    if calibration is None and has_joints:
        calibration = calibrate_sessions([trial], params=params).get(trial.session_id)

    kw: _FilterKw = {
        "rate_hz": rate,
        "window_s": params.smooth_window_s,
        "polyorder": params.smooth_polyorder,
    }
    activity = gestural_activity(joints, **kw) if has_joints else np.zeros(n)
    excursion = np.zeros(n)
    thr, noise, p_thr = np.inf, 0.0, None
    motion = np.zeros(n, dtype=bool)
    if has_joints and calibration is not None:
        thr, noise = calibration.activity_threshold, calibration.noise_level
        motion = activity > thr
        rest = calibration.rest_frames(trial.trial_index, n)
        if rest is not None and calibration.posture_threshold is not None:
            smooth = _smooth(joints, **kw)
            excursion = np.linalg.norm(smooth - rest, axis=1)
            p_thr = calibration.posture_threshold
            motion |= excursion > p_thr
    gap = max(round(params.gap_s * rate), 0)
    if gap and motion.any():
        padded = np.pad(motion, gap)
        motion = binary_closing(padded, structure=np.ones(2 * (gap // 2) + 1, dtype=bool))[gap:-gap]
    min_len = int(np.ceil(params.min_gesture_s * rate))
    for i0, i1 in _mask_runs(motion):
        if i1 - i0 < min_len:
            motion[i0:i1] = False

    if phrases is None:
        phrases = usable_phrases(trial, warnings)
        if params.phrase_merge_gap_s > 0:
            phrases = merge_phrases(
                phrases, max_gap_s=params.phrase_merge_gap_s, presses_s=button_presses_s(trial)
            )
    voice = np.zeros(n, dtype=bool)
    for p in phrases:
        i0 = int(np.ceil((p.start - trial.robot_t0_s) * rate - 1e-9))
        i1 = int(np.ceil((p.end - trial.robot_t0_s) * rate - 1e-9))
        voice[max(i0, 0) : max(min(i1, n), 0)] = True
    action_mask = motion | voice

    # Where posture is tracked, the arms back at rest (not a held pose mid-gesture) mark
    # where one action ends and the next begins.
    at_rest = excursion <= p_thr if p_thr is not None else None
    spans = _spans(times, rate, motion, phrases, activity, at_rest=at_rest)
    spans = [
        (s0, e0, k)
        for s0, e0, k in spans
        if e0 - s0
        >= (params.min_action_s if k >= 0 else max(params.min_action_s, params.min_silent_action_s))
    ]
    if not spans:
        warnings.append(f"{name}: no robot activity found (no motion above threshold, no phrases)")
    return SegmentationTrace(
        times_s=times,
        joints=joints if has_joints else np.zeros((0, N_JOINT_CHANNELS)),
        activity=activity,
        threshold=float(thr),
        noise_level=noise,
        excursion=excursion,
        posture_threshold=p_thr,
        motion_mask=motion,
        voice_mask=voice,
        action_mask=action_mask,
        spans_s=[(s0, e0) for s0, e0, _ in spans],
        phrases=[phrases[k] if k >= 0 else None for _, _, k in spans],
        warnings=warnings,
    )


def _spans(
    times: np.ndarray,
    rate: float,
    motion: np.ndarray,
    phrases: Sequence[Phrase],
    activity: np.ndarray,
    *,
    at_rest: np.ndarray | None = None,
) -> list[tuple[float, float, int]]:
    """Regions of (motion OR voice) as ``(start_s, end_s, phrase index or -1)``, split so each
    holds at most one phrase: between two phrases at the calmest frame of the gap, among its
    frames ``at_rest`` (per frame: the posture near rest) where it has any."""
    dt = 1.0 / rate
    # Intervals in time: motion runs (frame i covers [t_i, t_i + dt)) and phrase spans.
    intervals: list[tuple[float, float, int]] = []
    for i0, i1 in _mask_runs(motion):
        intervals.append((float(times[i0]), float(times[i1 - 1] + dt), -1))
    for k, p in enumerate(phrases):
        intervals.append((float(p.start), float(max(p.end, p.start + dt)), k))
    intervals.sort()
    regions: list[list[tuple[float, float, int]]] = []
    end = -np.inf
    for iv in intervals:
        if regions and iv[0] <= end:
            regions[-1].append(iv)
            end = max(end, iv[1])
        else:
            regions.append([iv])
            end = iv[1]
    out: list[tuple[float, float, int]] = []
    for reg in regions:
        start, stop = reg[0][0], max(iv[1] for iv in reg)
        ph = sorted({iv[2] for iv in reg if iv[2] >= 0})
        if len(ph) <= 1:
            out.append((start, stop, ph[0] if ph else -1))
            continue
        # Cut between consecutive phrases at the calmest frame of the gap, so each piece
        # holds one phrase and the motion nearest to it. A gesture holds still at its peak
        # too (a hand resting on the head): a calm frame with the arms at rest comes first.
        cuts = []
        for k0, k1 in itertools.pairwise(ph):
            a, b = phrases[k0].end, phrases[k1].start
            if b <= a:  # overlapping recognitions: cut in the middle of the overlap
                cuts.append(0.5 * (a + b))
                continue
            sel = np.flatnonzero((times >= a) & (times < b))
            if at_rest is not None and at_rest[sel].any():
                sel = sel[at_rest[sel]]
            cuts.append(float(times[sel[np.argmin(activity[sel])]]) if len(sel) else 0.5 * (a + b))
        bounds = [start, *cuts, stop]
        out.extend(
            (bounds[i], bounds[i + 1], ph[i])
            for i in range(len(bounds) - 1)
            if bounds[i + 1] > bounds[i]
        )
    return out


def segment_trial(
    trial: TrialRecording,
    *,
    params: SegmentationParams | None = None,
    calibration: SessionCalibration | None = None,
) -> list[Action]:
    """The robot actions of one trial, in time order (see :func:`trace_trial` for the signals)."""
    return actions_from_trace(trial, trace_trial(trial, params=params, calibration=calibration))


def actions_from_trace(trial: TrialRecording, trace: SegmentationTrace) -> list[Action]:
    """Cut the joints and the phrase of each span of ``trace`` into :class:`Action` objects.

    ``joints`` is the interpolated (unsmoothed) robot joint segment over the span, ``(0, 12)``
    when tracking was lost for the whole trial.
    """
    rate = trial.robot_rate_hz
    out = []
    for (start, end), phrase in zip(trace.spans_s, trace.phrases, strict=True):
        seg = action_joints(trial, trace.joints, start_s=start, end_s=end)
        out.append(
            Action(
                session_id=trial.session_id,
                trial_index=trial.trial_index,
                start_s=float(start),
                end_s=float(end),
                phrase=None if phrase is None else phrase.text,
                joints=seg,
                rate_hz=rate,
            )
        )
    return out


def action_joints(
    trial: TrialRecording, joints: np.ndarray, *, start_s: float, end_s: float
) -> np.ndarray:
    """The joint segment of the action over ``[start_s, end_s)`` of a trial.

    ``joints`` are the trial's robot joints with lost frames interpolated
    (:func:`interpolate_lost`); ``(0, 12)`` when none was tracked, and then so is the segment.
    Frames lost inside a tracked trial stay interpolated: over a gap, the postures on both
    sides still say more about the gesture than an unknown one would (measured: an action
    mostly lost taken as unknown cost as much skill accuracy as it gained).
    """
    n = len(joints)
    if n == 0:
        return np.zeros((0, N_JOINT_CHANNELS))
    rate = trial.robot_rate_hz
    i0 = int(np.clip(np.ceil((start_s - trial.robot_t0_s) * rate - 1e-9), 0, n - 1))
    i1 = int(np.clip(np.ceil((end_s - trial.robot_t0_s) * rate - 1e-9), i0 + 1, n))
    return joints[i0:i1].copy()


def _measured_frames(
    frames: np.ndarray, *, rate_hz: float, window_s: float, polyorder: int
) -> np.ndarray:
    """Frames whose smoothing window holds no lost sample: where ``g`` is a measured speed."""
    lost = ~np.isfinite(frames).all(axis=1)
    if not lost.any():
        return ~lost
    w = _window_frames(window_s, rate_hz, polyorder, len(frames))
    return ~binary_dilation(lost, structure=np.ones(max(w, 1), dtype=bool))


def _smooth(joints: np.ndarray, *, rate_hz: float, window_s: float, polyorder: int) -> np.ndarray:
    w = _window_frames(window_s, rate_hz, polyorder, len(joints))
    if w <= polyorder:
        return joints
    return savgol(joints, window=w, polyorder=polyorder)


def calibrate_sessions(
    trials: Sequence[TrialRecording], *, params: SegmentationParams
) -> dict[str, SessionCalibration]:
    """Fit each session's segmentation constants on the pooled frames of its trials.

    A single trial may hold too little rest (or too little motion) for a two-mode rule; a
    session holds plenty of both. Activity threshold: see :func:`adaptive_threshold`. Rest
    postures, the session's and each trial's own, and the posture threshold: see
    :func:`_rest_postures`. Explicit thresholds in ``params`` win.
    """
    by_session: dict[str, list[TrialRecording]] = {}
    for t in trials:
        by_session.setdefault(t.session_id, []).append(t)
    out = {}
    for sid, ts in by_session.items():
        acts, smooths, noises, weights, indices, rates = [], [], [], [], [], []
        measured: list[np.ndarray] = []
        for t in ts:
            joints, ok = interpolate_lost(t.robot_joints)
            if not ok or len(joints) < 5:
                continue
            kw: _FilterKw = {
                "rate_hz": t.robot_rate_hz,
                "window_s": params.smooth_window_s,
                "polyorder": params.smooth_polyorder,
            }
            acts.append(gestural_activity(joints, **kw))
            measured.append(_measured_frames(t.robot_joints, **kw))
            smooths.append(_smooth(joints, **kw))
            noises.append(activity_noise_level(joints, **kw, measured=measured[-1]))
            weights.append(len(joints))
            indices.append(t.trial_index)
            rates.append(t.robot_rate_hz)
        if not acts:
            continue
        noise = float(np.average(noises, weights=weights))
        # The threshold from measured speeds only: across a gap the interpolated joints move
        # at a constant speed or not at all (g = 0 at a held edge); those near-zero speeds put
        # the log-speed Otsu cut at 0, so the noise floor alone was the threshold.
        g = np.concatenate([a[m] for a, m in zip(acts, measured, strict=True)])
        thr = adaptive_threshold(g if len(g) else np.concatenate(acts), noise, params)
        rest, p_thr, trial_rest, track = _rest_postures(
            smooths, [a <= thr for a in acts], rates, indices, params=params
        )
        out[sid] = SessionCalibration(thr, noise, rest, p_thr, trial_rest, track)
    return out


def _rest_postures(
    smooths: Sequence[np.ndarray],
    stills: Sequence[np.ndarray],
    rates_hz: Sequence[float],
    trial_indices: Sequence[int],
    *,
    params: SegmentationParams,
) -> tuple[np.ndarray | None, float | None, dict[int, np.ndarray], dict[int, np.ndarray]]:
    """A session's rest posture and posture threshold, and where its rest moves, each trial's
    own rest and the rest around each of its frames (see :class:`SessionCalibration`).

    ``smooths`` and ``stills`` per trial: the smoothed joints and which frames are still. The
    session's rest is the median still posture. A trial's rest, where it holds still for
    :data:`TRIAL_REST_S`, is the median of its still frames (the wait for the child's answer
    lasts several seconds, a held pose one or two). The rest moves when those lie farther
    from the session's than :data:`MOVING_REST_RATIO` allows; it is then followed frame by
    frame (:func:`_rest_track`) and the posture threshold fitted on the still frames'
    distances from it (:func:`_posture_threshold`), and each trial's rest is taken again
    without the still frames of a held pose (farther from the followed rest than that).
    """
    if not params.use_posture or sum(int(m.sum()) for m in stills) < 5:
        return None, None, {}, {}
    rest = np.median(np.concatenate([s[m] for s, m in zip(smooths, stills, strict=True)]), axis=0)

    def threshold(rests: Sequence[np.ndarray]) -> float:
        if params.posture_threshold is not None:
            return float(params.posture_threshold)
        return _posture_threshold(smooths, stills, rests, params.noise_factor)

    steady: tuple[np.ndarray, float, dict[int, np.ndarray], dict[int, np.ndarray]] = (
        rest,
        threshold([rest] * len(smooths)),
        {},
        {},
    )
    own = [
        i for i, (m, r) in enumerate(zip(stills, rates_hz, strict=True))
        if m.sum() >= max(TRIAL_REST_S * r, 5)
    ]  # fmt: skip
    if not params.moving_rest or not own:
        return steady
    rests = {i: np.median(smooths[i][stills[i]], axis=0) for i in own}
    drift = np.median([np.linalg.norm(rests[i] - rest) for i in own])
    spread = np.median(
        np.concatenate([np.linalg.norm(smooths[i][stills[i]] - rests[i], axis=1) for i in own])
    )
    if drift <= MOVING_REST_RATIO * spread:
        return steady
    tracks = [
        _rest_track(s, m, rate_hz=r, fallback=rest)
        for s, m, r in zip(smooths, stills, rates_hz, strict=True)
    ]
    p_thr = threshold(tracks)
    # Again without the still frames of held poses, and settlings followed to the frame.
    near = [
        m & (np.linalg.norm(s - t, axis=1) <= p_thr)
        for s, m, t in zip(smooths, stills, tracks, strict=True)
    ]
    tracks = [
        _rest_track(s, m, rate_hz=r, fallback=rest, step_m=0.5 * p_thr)
        for s, m, r in zip(smooths, near, rates_hz, strict=True)
    ]
    p_thr = threshold(tracks)
    trial_rest = {
        trial_indices[i]: np.median(smooths[i][near[i]], axis=0)
        if near[i].sum() >= max(TRIAL_REST_S * rates_hz[i], 5)
        else rests[i]
        for i in own
    }
    return rest, p_thr, trial_rest, dict(zip(trial_indices, tracks, strict=True))


def _rest_track(
    smooth: np.ndarray,
    still: np.ndarray,
    *,
    rate_hz: float,
    fallback: np.ndarray,
    step_m: float | None = None,
) -> np.ndarray:
    """The rest around each frame ``(n, 12)``, every 0.5 s (linear in between): the median
    still posture over :data:`REST_WINDOW_S` before the frame or the one after it, whichever
    is the tighter (the smaller median distance of its frames from it; a Kuwahara filter),
    each from 1 s of still frames on; ``fallback`` where neither has that many. Where the arms
    settle elsewhere the window on one side holds one rest and the other a mix, so the rest
    followed steps there instead of blurring; a held pose mixes into both and is left out.
    With ``step_m``, between two centres whose rests differ by more than that, each frame
    takes the rest nearer its posture rather than a blend of the two."""
    n = len(smooth)
    centres = np.arange(0, n, max(1, round(0.5 * rate_hz)))
    values = _tighter_window_medians(
        np.ascontiguousarray(smooth, dtype=np.float64),
        np.flatnonzero(still),
        centres,
        round(REST_WINDOW_S * rate_hz),
        max(round(rate_hz), 5),
    )
    ok = ~np.isnan(values[:, 0])
    if not ok.any():
        return np.tile(fallback, (n, 1))
    x = np.arange(n)
    track = np.column_stack(
        [np.interp(x, centres[ok], values[ok, c]) for c in range(smooth.shape[1])]
    )
    if step_m is not None and ok.sum() > 1:
        # Between two centres whose rests differ by more than step_m (a settling), each frame
        # takes the one nearer its posture instead of a blend: the step is followed to the frame.
        cs, vs = centres[ok], values[ok]
        after = np.clip(np.searchsorted(cs, x), 1, len(cs) - 1)
        a, b = vs[after - 1], vs[after]
        step = np.linalg.norm(b - a, axis=1) > step_m
        nearer_a = np.linalg.norm(smooth - a, axis=1) <= np.linalg.norm(smooth - b, axis=1)
        pick = np.where(nearer_a[:, None], a, b)
        inside = step & (x > cs[after - 1]) & (x < cs[after])
        track[inside] = pick[inside]
    return track


@numba.njit(cache=True)
def _tighter_window_medians(
    smooth: np.ndarray, frames: np.ndarray, centres: np.ndarray, width: int, need: int
) -> np.ndarray:
    """:func:`_rest_track`'s medians: per centre, the per-channel median of the ``frames``
    (still frame indices, sorted) within ``width`` before it or after it, whichever window
    has the smaller median distance of its frames from that median (NaN where neither holds
    ``need`` frames)."""
    n_ch = smooth.shape[1]
    out = np.full((len(centres), n_ch), np.nan)
    for k in range(len(centres)):
        c = centres[k]
        best = np.inf
        for side in range(2):
            lo = np.searchsorted(frames, c - width if side == 0 else c)
            hi = np.searchsorted(frames, c + 1 if side == 0 else c + width + 1)
            if hi - lo < need:
                continue
            x = smooth[frames[lo:hi]]
            med = np.empty(n_ch)
            for ch in range(n_ch):
                med[ch] = np.median(x[:, ch])
            dist = np.empty(hi - lo)
            for i in range(hi - lo):
                acc = 0.0
                for ch in range(n_ch):
                    acc += (x[i, ch] - med[ch]) ** 2
                dist[i] = np.sqrt(acc)
            spread = np.median(dist)
            if spread < best:
                best = spread
                out[k] = med
    return out


def _posture_threshold(
    smooths: Sequence[np.ndarray],
    stills: Sequence[np.ndarray],
    rests: Sequence[np.ndarray],
    noise_factor: float,
) -> float:
    """The larger of ``noise_factor`` times the median distance of the still frames from rest
    (sway and jitter) and the Otsu cut of their log distance (rest versus held poses).
    ``rests`` per trial: its rest ``(12,)`` or the rest around each frame ``(n, 12)``."""
    e = np.concatenate(
        [
            np.linalg.norm(s[m] - (r[m] if r.ndim == 2 else r), axis=1)
            for s, m, r in zip(smooths, stills, rests, strict=True)
        ]
    )
    floor = noise_factor * float(np.median(e))
    pos = e[e > 0]
    cut = float(np.exp(otsu_threshold(np.log(pos)))) if len(pos) >= 2 else 0.0
    return max(cut, floor)


def gesture_share(trace: SegmentationTrace, start_s: float, end_s: float) -> float:
    """Share of the frames in ``[start_s, end_s)`` that the motion mask marks (moving or holding a
    pose away from rest): a unit-free measure of how gestural an action is (0 without joints)."""
    if len(trace.joints) == 0 or len(trace.motion_mask) == 0:
        return 0.0
    sel = (trace.times_s >= start_s) & (trace.times_s < end_s)
    return float(trace.motion_mask[sel].mean()) if sel.any() else 0.0
