"""The action distance D_a of the paper (eq. 3-4): gesture DTW plus phrase-embedding distance.

.. math::

    D_a(a_1, a_2) = \\alpha \\frac{dtw(j_1, j_2)}{\\min(|j_1|, |j_2|)} + \\beta \\lVert\\psi_1 - \\psi_2\\rVert
    \\qquad (3)

    \\alpha = c \\frac{G}{G + V}, \\quad \\beta = d \\frac{V}{G + V} \\qquad (4)

``dtw`` is tslearn's: the square root of the summed squared Euclidean frame distances along the
optimal warping path, no window. It is computed here by a numba kernel that runs over many
pairs in parallel (it returns the same values as ``tslearn.metrics.dtw``; tests check that).

Weightings (``weighting``):

``"paper"``
    eq. 4 as written: G = avg(g_1) + avg(g_2) (mean joint speed, units of the joints per second),
    V = 1 if either action has a phrase. G carries the joints' unit and V does not, so
    alpha/beta move if the joints are given in millimetres, and a held pose (low speed) loses
    its gesture weight.
``"unit_free"`` (default)
    eq. 4 with a dimensionless G: the share of each action's frames spent gesturing (moving or
    holding a pose away from rest, ``gesture_share`` from the segmentation), or, when that is
    not given, the mean speed in units of its fitted median.
``"constant"``
    alpha = c, beta = d * V.

Term scales (``term_scale``): ``"median"`` (unit-median scaling, c = gesture_weight / median
gesture term, d = verbal_weight / median phrase distance: the ``paper`` preset),
``"quantile"`` (default: each term replaced by its empirical CDF over the fitted pairs,
bounded and unit-free; the heavy-tailed DTW no longer swamps the phrase term) or ``"mixed"``.
DTW normalisation (``dtw_normalization``): ``"min"`` (eq. 3) or ``"sum"`` (default,
``n + m``, Sakoe & Chiba's symmetric normalisation).

One-arm actions (``mirror_one_arm``, default on; off in the ``paper`` preset): an action in
which one arm moves at least twice as much as the other is compared as if made with the right
arm (:func:`one_arm_as_right`), so which hand waved does not decide what was done.

An action without a phrase is compared verbally to one with a phrase at
``missing_phrase_distance`` (1 = the zero vector of the literal reading, sqrt(2) = an
unrelated phrase); two actions without phrases have no verbal term (V = 0). An action without
joints (tracking lost for the whole trial) has an unknown gesture, not an absent one: its
gesture term with any action is the fitted pairs' median and its G the fitted actions' median,
so it sits neither near nor far from anything by its motion. (Left out, the term made such
actions near everything with like words: one lost trial per session merged 12 skills into 8.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from backend.learning.params import check_choice
from backend.learning.segmentation import gestural_activity

Segment = tuple[np.ndarray, np.ndarray | None]


# --------------------------------------------------------------------------- DTW kernels


@numba.njit(cache=True, nogil=True)
def _dtw_pair(
    x: np.ndarray, x0: int, x1: int, y: np.ndarray, y0: int, y1: int, buf: np.ndarray
) -> float:
    """tslearn's dtw of frames ``x[x0:x1]`` and ``y[y0:y1]``: sqrt of the min-cost warping path
    of squared Euclidean frame distances (two rolling rows, no window)."""
    n, m = x1 - x0, y1 - y0
    d = x.shape[1]
    prev = buf[0]
    cur = buf[1]
    for j in range(m + 1):
        prev[j] = np.inf
    prev[0] = 0.0
    for i in range(n):
        cur[0] = np.inf
        xi = x[x0 + i]
        for j in range(m):
            yj = y[y0 + j]
            s = 0.0
            for k in range(d):
                diff = xi[k] - yj[k]
                s += diff * diff
            best = prev[j]
            if prev[j + 1] < best:
                best = prev[j + 1]
            if cur[j] < best:
                best = cur[j]
            cur[j + 1] = s + best
        prev, cur = cur, prev
    return math.sqrt(prev[m])


@numba.njit(cache=True, parallel=True, nogil=True)
def _dtw_pairs(
    data_a: np.ndarray,
    off_a: np.ndarray,
    data_b: np.ndarray,
    off_b: np.ndarray,
    pairs: np.ndarray,
    max_len: int,
    n_chunks: int,
) -> np.ndarray:
    n_pairs = pairs.shape[0]
    out = np.empty(n_pairs)
    chunk = (n_pairs + n_chunks - 1) // n_chunks
    for c in numba.prange(n_chunks):
        buf = np.empty((2, max_len + 1))
        for p in range(c * chunk, min((c + 1) * chunk, n_pairs)):
            i, j = pairs[p, 0], pairs[p, 1]
            out[p] = _dtw_pair(data_a, off_a[i], off_a[i + 1], data_b, off_b[j], off_b[j + 1], buf)
    return out


def _pack(segments: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack segments: ``data[offsets[i]:offsets[i + 1]]`` is segment ``i`` (row-major frames)."""
    lengths = np.array([len(s) for s in segments], dtype=np.int64)
    offsets = np.zeros(len(segments) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    dim = segments[0].shape[1] if len(segments) else 12
    if len(segments) and offsets[-1]:
        data = np.ascontiguousarray(np.concatenate(segments), dtype=np.float64)
    else:
        data = np.zeros((0, dim))
    return data, offsets


def dtw_pairs(
    segments_a: Sequence[np.ndarray], segments_b: Sequence[np.ndarray], pairs: np.ndarray
) -> np.ndarray:
    """DTW (tslearn's definition) of ``segments_a[i]`` and ``segments_b[j]`` for each row (i, j) of ``pairs``."""
    pairs = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return np.zeros(0)
    da, oa = _pack(segments_a)
    db, ob = _pack(segments_b)
    return _dtw_packed(da, oa, db, ob, pairs)


def _dtw_packed(
    da: np.ndarray, oa: np.ndarray, db: np.ndarray, ob: np.ndarray, pairs: np.ndarray
) -> np.ndarray:
    if len(pairs) == 0:
        return np.zeros(0)
    max_len = int(max(np.diff(ob).max(initial=0), 1))
    # A few chunks per thread balance the uneven pair costs across cores.
    n_chunks = max(1, min(len(pairs), numba.get_num_threads() * 8))
    return _dtw_pairs(da, oa, db, ob, pairs, max_len, n_chunks)


def dtw_matrix(
    segments_a: Sequence[np.ndarray], segments_b: Sequence[np.ndarray] | None = None
) -> np.ndarray:
    """Matrix of DTW distances; with one argument, the symmetric matrix (upper triangle computed once)."""
    if segments_b is None:
        n = len(segments_a)
        iu = np.triu_indices(n, k=1)
        pairs = np.column_stack(iu)
        out = np.zeros((n, n))
        vals = dtw_pairs(segments_a, segments_a, pairs)
        out[iu] = vals
        out.T[iu] = vals
        return out
    na, nb = len(segments_a), len(segments_b)
    ii, jj = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    pairs = np.column_stack([ii.ravel(), jj.ravel()])
    return dtw_pairs(segments_a, segments_b, pairs).reshape(na, nb)


def warm_up() -> None:
    """Compile (or load from numba's cache) the DTW kernels, once per process."""
    x = np.zeros((3, 12))
    dtw_matrix([x, x])
    dtw_matrix([x], [x, x])


# --------------------------------------------------------------------------- actions


WEIGHTINGS = ("paper", "unit_free", "constant")
"""Eq. 4's weightings (see :class:`ActionDistance`)."""
TERM_SCALES = ("quantile", "mixed", "median")
"""How the gesture and verbal terms are put in common units (see :class:`ActionDistance`)."""


def mirror_arms(frames: np.ndarray) -> np.ndarray:
    """Swap the arms and flip x: the same gesture made with the other hand (the body frame's
    x points to the demonstrator's left from between the shoulders, or is relative to a
    symmetric rest posture)."""
    m = np.concatenate([frames[:, 6:12], frames[:, 0:6]], axis=1)
    m[:, 0::3] *= -1.0
    return m


ONE_ARM_RATIO = 2.0
"""An action is one-armed when one arm moves at least this many times as much as the other."""


def one_arm_as_right(joints: np.ndarray) -> np.ndarray:
    """A one-arm action as if made with the right arm; anything else unchanged.

    People wave or point with either hand, and which one carries no meaning in this protocol,
    so a left-arm wave should be as near a right-arm wave as two right-arm waves are. An arm's
    movement is the RMS distance of its hand and elbow from their mean positions over the
    action (tracker noise barely moves it).
    """
    if joints.ndim != 2 or joints.shape[1] != 12 or len(joints) < 2:
        return joints
    spread = joints - joints.mean(axis=0)
    left = float(np.sqrt(np.mean(spread[:, 0:6] ** 2)))
    right = float(np.sqrt(np.mean(spread[:, 6:12] ** 2)))
    if left <= ONE_ARM_RATIO * right:
        return joints
    return np.ascontiguousarray(mirror_arms(joints))


def hand_reach(frames: np.ndarray) -> np.ndarray:
    """Per frame, how far the farther hand is from the origin (frames relative to rest:
    the distance from rest, in the frames' unit)."""
    if len(frames) == 0:
        return np.zeros(0)
    return np.maximum(
        np.linalg.norm(frames[:, 0:3], axis=1), np.linalg.norm(frames[:, 6:9], axis=1)
    )


def active_part(frames: np.ndarray, *, reach: float, pad_frames: int = 0) -> np.ndarray | None:
    """The frames from the first to the last in which a hand is more than ``reach`` from
    rest (frames relative to rest), ``pad_frames`` more either side; None when fewer than
    two frames are so far out (the hands stayed at rest)."""
    away = np.flatnonzero(hand_reach(frames) > reach)
    if len(away) < 2:
        return None
    start, end = max(int(away[0]) - pad_frames, 0), int(away[-1]) + 1 + pad_frames
    return np.ascontiguousarray(frames[start:end])


def mean_activity(joints: np.ndarray, *, rate_hz: float) -> float:
    """avg(g) of eq. 4 over a segment: the mean of the gestural activity g (joint units per second)."""
    if len(joints) < 2:
        return 0.0
    return float(gestural_activity(joints, rate_hz=rate_hz).mean())


@dataclass(frozen=True)
class ActionSet:
    """Actions packed for fast D_a queries (build with :meth:`ActionDistance.prepare`)."""

    segments: tuple[np.ndarray, ...]
    data: np.ndarray  # all segments stacked, (sum of lengths, d)
    offsets: np.ndarray  # segment i is data[offsets[i]:offsets[i + 1]]
    lengths: np.ndarray
    has_joints: np.ndarray
    embeddings: np.ndarray
    has_phrase: np.ndarray
    activity: np.ndarray  # per action: mean speed (units/s), or a gesture share in [0, 1]
    activity_is_share: bool = False

    def __len__(self) -> int:
        return len(self.segments)

    def subset(self, index: Sequence[int] | np.ndarray) -> ActionSet:
        idx = np.asarray(index, dtype=np.int64)
        segments = tuple(self.segments[i] for i in idx)
        data, offsets = _pack(segments)
        return ActionSet(
            segments=segments,
            data=data,
            offsets=offsets,
            lengths=self.lengths[idx],
            has_joints=self.has_joints[idx],
            embeddings=self.embeddings[idx],
            has_phrase=self.has_phrase[idx],
            activity=self.activity[idx],
            activity_is_share=self.activity_is_share,
        )


class ActionDistance:
    """The fitted action metric D_a (eq. 3-4), for robot actions or the child's state alike.

    Parameters
    ----------
    gesture_weight, verbal_weight:
        ``c`` and ``d`` of eq. 4, in units of each term's fitted median (so 1 and 1 weigh the
        two modalities equally).
    weighting:
        ``"unit_free"`` (default) or ``"paper"``; see the module docstring.
    missing_phrase_distance:
        Verbal distance between an action with a phrase and one without.
    rate_hz:
        Frame rate of the joint segments, for the activity G of eq. 4.
    max_fit_pairs:
        Pairs sampled to estimate the scales in :meth:`fit`.
    random_state:
        Seed of that sample.
    mirror_one_arm:
        Compare one-arm actions as if made with the right arm (:func:`one_arm_as_right`).

    Fitted attributes
    -----------------
    gesture_scale_:
        Median normalised DTW ``dtw / min(|j1|, |j2|)`` over the sampled pairs (joint units).
    verbal_scale_:
        Median ``||psi1 - psi2||`` over sampled pairs that both have a phrase.
    n_fit_actions_:
        Number of actions the scales came from.
    """

    def __init__(
        self,
        *,
        gesture_weight: float = 1.0,
        verbal_weight: float = 1.0,
        weighting: str = "unit_free",
        term_scale: str = "quantile",
        dtw_normalization: str = "sum",
        missing_phrase_distance: float = math.sqrt(2.0),
        rate_hz: float = 20.0,
        max_fit_pairs: int = 20000,
        random_state: int | None = 0,
        combine: str = "sum",
        mirror_one_arm: bool = True,
    ) -> None:
        self.combine = combine
        self.mirror_one_arm = mirror_one_arm
        self.gesture_weight = gesture_weight
        self.verbal_weight = verbal_weight
        self.weighting = weighting
        self.term_scale = term_scale
        for name, value, allowed in (
            ("weighting", weighting, WEIGHTINGS),
            ("term_scale", term_scale, TERM_SCALES),
            ("dtw_normalization", dtw_normalization, ("min", "sum")),
            ("combine", combine, ("sum", "max")),
        ):
            check_choice(name, value, allowed)
        self.dtw_normalization = dtw_normalization
        self.missing_phrase_distance = missing_phrase_distance
        self.rate_hz = rate_hz
        self.max_fit_pairs = max_fit_pairs
        self.random_state = random_state

    # ------------------------------------------------------------------ packing

    def prepare(
        self,
        joints: Sequence[np.ndarray],
        embeddings: Sequence[np.ndarray | None],
        *,
        gesture_share: Sequence[float] | None = None,
    ) -> ActionSet:
        """Pack actions: joints ``(n_i, d)`` (``n_i = 0`` for no tracking) and unit embeddings or None.

        ``gesture_share`` (optional, per action, in [0, 1]): the share of the action's frames in
        which the demonstrator was gesturing (moving or holding a pose away from rest), as the
        segmentation measured it; the unit-free eq. 4 uses it as G. Without it G comes from
        the joints' mean speed in units of its fitted median.
        """
        if len(joints) != len(embeddings):
            raise ValueError(f"{len(joints)} joint segments but {len(embeddings)} embeddings")
        segs = []
        for j in joints:
            a = np.ascontiguousarray(j, dtype=np.float64)
            if a.ndim != 2:
                raise ValueError(
                    f"joint segment must be 2-D (frames, channels), got shape {a.shape}"
                )
            if not np.isfinite(a).all():
                raise ValueError("joint segments must be finite (interpolate lost frames first)")
            segs.append(one_arm_as_right(a) if self.mirror_one_arm else a)
        lengths = np.array([len(s) for s in segs], dtype=np.int64)
        dim = next((e.shape[0] for e in embeddings if e is not None), 1)
        emb = np.zeros((len(embeddings), dim))
        has_phrase = np.zeros(len(embeddings), dtype=bool)
        for i, e in enumerate(embeddings):
            if e is not None:
                emb[i] = e
                has_phrase[i] = True
        if gesture_share is not None:
            activity = np.clip(
                np.asarray(gesture_share, dtype=np.float64).reshape(len(segs)), 0.0, 1.0
            )
        else:
            activity = np.array([mean_activity(s, rate_hz=self.rate_hz) for s in segs])
        activity = np.where(lengths > 0, activity, 0.0)
        data, offsets = _pack(segs)
        return ActionSet(
            tuple(segs),
            data,
            offsets,
            lengths,
            lengths > 0,
            emb,
            has_phrase,
            activity,
            activity_is_share=gesture_share is not None,
        )

    def _as_set(self, actions: ActionSet | Sequence[Segment]) -> ActionSet:
        if isinstance(actions, ActionSet):
            return actions
        return self.prepare([a[0] for a in actions], [a[1] for a in actions])

    # ------------------------------------------------------------------ fitting

    def fit(
        self, actions: ActionSet | Sequence[Segment], *, activity_scale: float | None = None
    ) -> ActionDistance:
        """Estimate the terms' scales (unit-median scaling) from a sample of pairs of ``actions``.

        ``activity_scale``: the median speed of these actions' joints when already known (a
        variant of a metric fitted on the same actions), to skip measuring it again.
        """
        s = self._as_set(actions)
        n = len(s)
        rng = np.random.default_rng(self.random_state)
        iu = np.triu_indices(n, k=1)
        pairs = np.column_stack(iu)
        if len(pairs) > self.max_fit_pairs:
            pairs = pairs[rng.choice(len(pairs), self.max_fit_pairs, replace=False)]
        g = pairs[s.has_joints[pairs[:, 0]] & s.has_joints[pairs[:, 1]]]
        eg = self._gesture_terms(s, s, g)
        self.gesture_scale_ = _positive_median(eg)
        v = pairs[s.has_phrase[pairs[:, 0]] & s.has_phrase[pairs[:, 1]]]
        ev = np.linalg.norm(s.embeddings[v[:, 0]] - s.embeddings[v[:, 1]], axis=1)
        self.verbal_scale_ = _positive_median(ev)
        self.gesture_quantiles_ = _quantile_grid(eg)
        if activity_scale is not None:
            self.activity_scale_ = float(activity_scale)
        elif s.activity_is_share:  # keep a speed scale for later queries that bring no share
            speeds = np.array(
                [mean_activity(x, rate_hz=self.rate_hz) for x in s.segments if len(x)]
            )
            self.activity_scale_ = _positive_median(speeds)
        else:
            self.activity_scale_ = _positive_median(s.activity[s.has_joints])
        self.verbal_quantiles_ = _quantile_grid(ev)
        shares = s.activity[s.has_joints] if s.activity_is_share else np.zeros(0)
        self.typical_share_ = float(np.median(shares)) if len(shares) else 0.5
        self.n_fit_actions_ = n
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "gesture_scale_"):
            raise RuntimeError("ActionDistance is not fitted: call fit() first")

    # ------------------------------------------------------------------ terms

    def _gesture_terms(self, a: ActionSet, b: ActionSet, pairs: np.ndarray) -> np.ndarray:
        """dtw(j1, j2) / min(|j1|, |j2|) for each pair (eq. 3, first term without alpha)."""
        if len(pairs) == 0:
            return np.zeros(0)
        raw = _dtw_packed(a.data, a.offsets, b.data, b.offsets, pairs)
        la, lb = a.lengths[pairs[:, 0]], b.lengths[pairs[:, 1]]
        if self.dtw_normalization == "sum":
            # Sakoe & Chiba's symmetric normalisation: n + m bounds the warping path's length,
            # so a long and a short segment are not compared at the short one's scale.
            return raw / np.maximum(la + lb, 1)
        return raw / np.maximum(np.minimum(la, lb), 1)

    def terms(
        self, a: ActionSet | Sequence[Segment], b: ActionSet | Sequence[Segment] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Matrices (gesture term, verbal term, alpha, beta) of eq. 3-4 for all pairs of ``a`` x ``b``.

        ``D_a = alpha * gesture + beta * verbal`` elementwise.
        """
        sa = self._as_set(a)
        sb = None if b is None else self._as_set(b)
        gest, verbal = self.scaled_terms(sa, sb)
        alpha, beta = self.weights(sa, sb)
        return gest, verbal, alpha, beta

    def scaled_terms(
        self, a: ActionSet | Sequence[Segment], b: ActionSet | Sequence[Segment] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The gesture and verbal terms of eq. 3 for all pairs, on the fitted scales (no weights)."""
        sa = self._as_set(a)
        sb = None if b is None else self._as_set(b)
        return self.gesture_term(sa, sb), self.verbal_term(sa, sb)

    def gesture_term(
        self, a: ActionSet | Sequence[Segment], b: ActionSet | Sequence[Segment] | None = None
    ) -> np.ndarray:
        """Eq. 3's gesture term (normalised DTW) for all pairs, on the fitted scale."""
        sa, sb, symmetric = self._pair_sets(a, b)
        gest = np.zeros((len(sa), len(sb)))
        both_j = sa.has_joints[:, None] & sb.has_joints[None, :]
        if symmetric:
            iu = np.triu_indices(len(sa), k=1)
            pairs = np.column_stack(iu)
            pairs = pairs[both_j[iu]]
            vals = self._gesture_terms(sa, sb, pairs)
            gest[pairs[:, 0], pairs[:, 1]] = vals
            gest[pairs[:, 1], pairs[:, 0]] = vals
        else:
            pairs = np.argwhere(both_j)
            gest[pairs[:, 0], pairs[:, 1]] = self._gesture_terms(sa, sb, pairs)
        if not both_j.all():
            # A lost gesture is unknown, not absent: the typical (median) pair's term.
            gest = np.where(both_j, gest, self.gesture_scale_)
            if symmetric:
                np.fill_diagonal(gest, 0.0)
        if self.term_scale in ("quantile", "mixed"):
            # Gesture DTW is heavy-tailed: its rank among the fitted pairs (empirical CDF),
            # bounded and unit-free.
            gest = _cdf(gest, self.gesture_quantiles_)
        return gest

    def verbal_term(
        self, a: ActionSet | Sequence[Segment], b: ActionSet | Sequence[Segment] | None = None
    ) -> np.ndarray:
        """Eq. 3's verbal term (embedding distance) for all pairs, on the fitted scale."""
        sa, sb, symmetric = self._pair_sets(a, b)
        na, nb = len(sa), len(sb)
        pa, pb = sa.has_phrase[:, None], sb.has_phrase[None, :]
        # ||psi1 - psi2|| for unit vectors, from the Gram matrix (clipped for rounding).
        ea, eb = sa.embeddings, sb.embeddings
        if ea.shape[1] != eb.shape[1]:  # a side without any phrase has placeholder width
            if not sa.has_phrase.any():
                ea = np.zeros((na, eb.shape[1]))
            else:
                eb = np.zeros((nb, ea.shape[1]))
        gram = ea @ eb.T
        arg = 2.0 - 2.0 * gram
        arg[arg < 1e-12] = 0.0  # identical phrases: rounding, not distance
        verbal = np.sqrt(np.minimum(arg, 4.0))
        verbal = np.where(pa & pb, verbal, np.where(pa | pb, self.missing_phrase_distance, 0.0))
        if symmetric:
            np.fill_diagonal(verbal, 0.0)
        if self.term_scale == "quantile":
            # With "mixed" the phrase distance keeps its unit-median scale (its low range,
            # paraphrase vs. related vs. unrelated, matters).
            verbal = np.where(verbal > 0, _cdf(verbal, self.verbal_quantiles_), 0.0)
        return verbal

    def _pair_sets(
        self, a: ActionSet | Sequence[Segment], b: ActionSet | Sequence[Segment] | None
    ) -> tuple[ActionSet, ActionSet, bool]:
        """Both sides packed, and whether the pairs are ``a`` with itself."""
        self._check_fitted()
        sa = self._as_set(a)
        return sa, sa if b is None else self._as_set(b), b is None

    def weights(
        self,
        a: ActionSet | Sequence[Segment],
        b: ActionSet | Sequence[Segment] | None = None,
        *,
        pair_activity: str = "sum",
    ) -> tuple[np.ndarray, np.ndarray]:
        """alpha and beta of eq. 4 for all pairs (``c`` and ``d`` included).

        ``pair_activity``: a pair's G is ``"sum"``, ``avg(g_1) + avg(g_2)`` as eq. 4 has it,
        or ``"either"``, twice the larger of the two, as V counts a phrase in either action:
        one action gesturing and the other not weighs the gesture term as two gesturing do.
        """
        sa, sb, _ = self._pair_sets(a, b)
        na, nb = len(sa), len(sb)
        v_ind = (sa.has_phrase[:, None] | sb.has_phrase[None, :]).astype(np.float64)
        if self.term_scale == "quantile":
            cg, cv = self.gesture_weight, self.verbal_weight
        elif self.term_scale == "mixed":
            cg, cv = self.gesture_weight, self.verbal_weight / self.verbal_scale_
        else:  # unit-median scaling: c = weight / median term
            cg, cv = (
                self.gesture_weight / self.gesture_scale_,
                self.verbal_weight / self.verbal_scale_,
            )
        if self.weighting in ("paper", "unit_free"):
            act_a, act_b = self._activity(sa), self._activity(sb)
            if self.weighting == "unit_free":
                # G without units: a gesture share, or the speed in units of its median.
                act_a = act_a if sa.activity_is_share else act_a / self.activity_scale_
                act_b = act_b if sb.activity_is_share else act_b / self.activity_scale_
            if pair_activity == "sum":
                g_sum = act_a[:, None] + act_b[None, :]
            elif pair_activity == "either":
                g_sum = 2.0 * np.maximum(act_a[:, None], act_b[None, :])
            else:
                raise ValueError(f"pair_activity must be 'sum' or 'either', got {pair_activity!r}")
            denom = g_sum + v_ind
            with np.errstate(invalid="ignore", divide="ignore"):
                alpha = np.where(denom > 0, g_sum / denom, 0.0)
                beta = np.where(denom > 0, v_ind / denom, 0.0)
        else:  # "constant" (__init__ takes no other word)
            alpha = np.ones((na, nb))
            beta = v_ind
        alpha = alpha * cg
        beta = beta * cv
        return alpha, beta

    def _activity(self, s: ActionSet) -> np.ndarray:
        """Each action's G; a lost gesture moves as the median fitted action does (in the units
        of ``s``'s activity, share or speed)."""
        if s.has_joints.all():
            return s.activity
        typical = self.typical_share_ if s.activity_is_share else self.activity_scale_
        return np.where(s.has_joints, s.activity, typical)

    # ------------------------------------------------------------------ D_a

    def pairwise(
        self, a: ActionSet | Sequence[Segment], b: ActionSet | Sequence[Segment] | None = None
    ) -> np.ndarray:
        """D_a for all pairs: ``(len(a), len(b))``, or the symmetric ``(len(a), len(a))`` matrix."""
        gest, verbal, alpha, beta = self.terms(a, b)
        out = self.combine_parts(alpha * gest, beta * verbal)
        if b is None:
            np.fill_diagonal(out, 0.0)
        return out

    def combine_parts(self, gesture_part: np.ndarray, verbal_part: np.ndarray) -> np.ndarray:
        """D_a from its weighted parts (``alpha * gesture``, ``beta * verbal``) by ``combine``."""
        if self.combine == "max":
            return np.maximum(gesture_part, verbal_part)
        return gesture_part + verbal_part

    def one_to_many(
        self, query: Segment | ActionSet, table: ActionSet | Sequence[Segment]
    ) -> np.ndarray:
        """D_a from one action (joints, embedding or None) to every action of ``table``: ``(len(table),)``.

        Pass ``table`` as a prepared :class:`ActionSet` for repeated queries (the live policy).
        """
        q = query if isinstance(query, ActionSet) else self.prepare([query[0]], [query[1]])
        return self.pairwise(q, self._as_set(table))[0]

    def get_params(self) -> dict:
        return {
            "gesture_weight": self.gesture_weight,
            "verbal_weight": self.verbal_weight,
            "weighting": self.weighting,
            "term_scale": self.term_scale,
            "dtw_normalization": self.dtw_normalization,
            "missing_phrase_distance": self.missing_phrase_distance,
            "rate_hz": self.rate_hz,
            "max_fit_pairs": self.max_fit_pairs,
            "random_state": self.random_state,
            "combine": self.combine,
            "mirror_one_arm": self.mirror_one_arm,
        }

    def to_dict(self) -> dict:
        """Parameters and fitted scales, JSON-ready (to store beside a model)."""
        out: dict[str, Any] = {"params": self.get_params()}
        if hasattr(self, "gesture_scale_"):
            out["gesture_scale_"] = self.gesture_scale_
            out["verbal_scale_"] = self.verbal_scale_
            out["n_fit_actions_"] = self.n_fit_actions_
            out["activity_scale_"] = self.activity_scale_
            out["typical_share_"] = self.typical_share_
            out["gesture_quantiles_"] = self.gesture_quantiles_.tolist()
            out["verbal_quantiles_"] = self.verbal_quantiles_.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict) -> ActionDistance:
        """Rebuild a (fitted) metric from :meth:`to_dict`."""
        # Metrics stored before one-arm mirroring existed compared joints as they were.
        out = cls(**{"mirror_one_arm": False, **data["params"]})
        if "gesture_scale_" in data:
            out.gesture_scale_ = float(data["gesture_scale_"])
            out.verbal_scale_ = float(data["verbal_scale_"])
            out.n_fit_actions_ = int(data["n_fit_actions_"])
            out.activity_scale_ = float(data.get("activity_scale_", 1.0))
            out.typical_share_ = float(data.get("typical_share_", 0.5))
            out.gesture_quantiles_ = np.asarray(
                data.get("gesture_quantiles_", _quantile_grid(np.zeros(0)))
            )
            out.verbal_quantiles_ = np.asarray(
                data.get("verbal_quantiles_", _quantile_grid(np.zeros(0)))
            )
        return out


_LEVELS = np.linspace(0.0, 1.0, 513)


def _quantile_grid(values: np.ndarray) -> np.ndarray:
    """513 quantiles of a term over the fitted pairs (its empirical CDF, compactly)."""
    v = values[np.isfinite(values)]
    if len(v) == 0:
        return np.linspace(0.0, 1.0, len(_LEVELS))
    return np.quantile(v, _LEVELS)


def _cdf(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Empirical CDF from a quantile grid; ties resolved to the highest level (P(X <= x))."""
    xp, idx = np.unique(grid[::-1], return_index=True)
    fp = _LEVELS[::-1][idx]
    if len(xp) == 1:
        return (x >= xp[0]).astype(np.float64)
    return np.interp(x, xp, fp)


def _positive_median(values: np.ndarray) -> float:
    """Median of the positive values, 1.0 if there are none (a term that never varies)."""
    v = values[np.isfinite(values) & (values > 0)]
    return float(np.median(v)) if len(v) else 1.0
