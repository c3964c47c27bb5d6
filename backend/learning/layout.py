"""A picture of clusters: a skill's actions laid out in the plane so that D_a is kept.

The repair page draws each skill's actions as points coloured by their behavior: an action
that sits among another behavior's points is a likely repair. The layout starts from
classical (Torgerson) multidimensional scaling of the D_a matrix (Torgerson 1952; Borg & Groenen,
*Modern Multidimensional Scaling*, ch. 12): with squared distances ``D2`` and the centring
matrix ``J = I - 11^T / n``, ``B = -1/2 J D2 J`` is the Gram matrix of points that have those
distances, and its top eigenvectors scaled by ``sqrt(eigenvalue)`` are the best
``n_components``-dimensional coordinates in the least-squares sense on ``B``. D_a is no
Euclidean metric (DTW is not), so ``B`` has negative eigenvalues too;
``explained_ratio_`` says how much of the positive part the picture holds.

Classical MDS keeps the large distances first: a behavior whose actions are all about
equally alike has its spread in many small eigenvalues, not in the two drawn, so its dots
stack on one spot. :class:`ActionMap` (what the repair page draws) therefore starts from
the classical layout and moves it to the nearest minimum of the stress (SMACOF, de Leeuw
1977; scikit-learn's :func:`~sklearn.manifold.smacof`), which fits every distance in the
plane at once and spreads such a behavior out. Its fidelity is Kruskal's stress-1. (On the
12 skills of a learned simulated dataset the picture's nearest dot shares the action's
behavior as often as its nearest action in D_a does, and the drawn distances keep D_a's
order with Spearman 0.96.)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.manifold import smacof

from backend.learning.distance import ActionDistance
from backend.learning.executed import action_distance_parts, trial_openings
from backend.learning.recordings import BehaviorModel
from backend.learning.refinements import reweigh_by_opening


def _symmetric(distances: np.ndarray) -> np.ndarray:
    """A square, finite distance matrix, symmetrised (D_a is symmetric up to rounding) with a
    zero diagonal; anything else is refused by name."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise ValueError(f"distances must be a square matrix, got shape {d.shape}")
    if not np.isfinite(d).all():
        i, j = (int(v) for v in np.argwhere(~np.isfinite(d))[0])
        raise ValueError(f"distances must be finite, got {d[i, j]} at ({i}, {j})")
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    return d


class ClassicalMDS:
    """Classical MDS of a precomputed distance matrix.

    Parameters
    ----------
    n_components:
        Dimensions of the layout (2 for a picture).

    Attributes (after :meth:`fit`)
    ------------------------------
    embedding_:
        ``(n, n_components)`` coordinates, in the distances' units. Axes are ordered by
        eigenvalue; each axis's sign is fixed so that its largest-magnitude coordinate is
        positive (eigenvectors have no sign of their own: the same data draws the same way).
    eigenvalues_:
        The ``n_components`` eigenvalues used (negative ones clipped to 0: that axis is flat).
    explained_ratio_:
        Their sum over the sum of all positive eigenvalues of ``B``, in [0, 1] (1: the
        distances are exactly those of points in that many dimensions).
    """

    def __init__(self, n_components: int = 2) -> None:
        self.n_components = n_components

    def fit(self, distances: np.ndarray) -> ClassicalMDS:
        d = _symmetric(distances)
        if self.n_components < 1:
            raise ValueError(f"n_components must be at least 1, got {self.n_components}")
        n, k = len(d), self.n_components
        if n == 0:
            self.embedding_ = np.zeros((0, k))
            self.eigenvalues_ = np.zeros(k)
            self.explained_ratio_ = 1.0
            return self
        sq = d**2
        # Double centring, B = -1/2 J D2 J, without forming J.
        b = -0.5 * (sq - sq.mean(axis=0)[None, :] - sq.mean(axis=1)[:, None] + sq.mean())
        vals, vecs = np.linalg.eigh(b)  # ascending
        order = np.argsort(vals)[::-1]
        vals, vecs = vals[order], vecs[:, order]
        top = np.clip(vals[:k], 0.0, None)
        coords = np.zeros((n, k))
        m = min(k, n)
        coords[:, :m] = vecs[:, :m] * np.sqrt(top[:m])[None, :]
        for j in range(m):
            i = int(np.argmax(np.abs(coords[:, j])))
            if coords[i, j] < 0:
                coords[:, j] = -coords[:, j]
        positive = vals[vals > 0].sum()
        self.embedding_ = coords
        self.eigenvalues_ = np.pad(top[:m], (0, k - m))
        self.explained_ratio_ = float(top[:m].sum() / positive) if positive > 0 else 1.0
        return self

    def fit_transform(self, distances: np.ndarray) -> np.ndarray:
        return self.fit(distances).embedding_


STRESS_WORDS = ((0.05, "excellent"), (0.1, "good"), (0.2, "fair"))
"""Kruskal's (1964) reading of stress-1; above 0.2 the picture is poor."""


class ActionMap:
    """The repair page's picture of a skill: its actions in the plane.

    Attributes (after :meth:`fit`)
    ------------------------------
    embedding_:
        ``(n, 2)`` coordinates in D_a units.
    stress_:
        Kruskal's stress-1 of the layout against D_a,
        ``sqrt(sum (|x_i - x_j| - d_ij)^2 / sum d_ij^2)``: 0 is exact.
    fit_word_:
        ``stress_`` read as Kruskal did: excellent, good, fair or poor.
    """

    def __init__(self, *, max_iter: int = 300) -> None:
        self.max_iter = max_iter

    def fit(self, distances: np.ndarray) -> ActionMap:
        target = _symmetric(distances)
        init = ClassicalMDS(n_components=2).fit(target).embedding_
        n = len(target)
        if n > 2 and np.ptp(init) > 0:
            xy, _ = smacof(
                target, n_components=2, init=init, n_init=1, max_iter=self.max_iter, eps=1e-6
            )
        else:  # nothing to improve: 0-2 points, or all in one place
            xy = init
        iu = np.triu_indices(n, 1)
        drawn = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2)[iu]
        want = target[iu]
        denom = float((want**2).sum())
        self.embedding_ = np.asarray(xy, dtype=np.float64)
        self.stress_ = float(np.sqrt(((drawn - want) ** 2).sum() / denom)) if denom > 0 else 0.0
        self.fit_word_ = next((w for lim, w in STRESS_WORDS if self.stress_ <= lim), "poor")
        return self


def skill_distances(
    model: BehaviorModel,
    indices: np.ndarray,
    *,
    distance: ActionDistance,
    embedder: Any,
    reweigh: bool,
) -> tuple[np.ndarray, float | None]:
    """The distances between a skill's actions ``indices`` that its behaviors were cut on.

    With ``reweigh`` (the default preset's ``behavior_modality="opening"``, eq. 3 summed):
    D_a with its gesture part reweighed against its verbal part as
    :func:`~backend.learning.refinements.reweigh_by_opening` chooses for these actions (the
    trial-opening ones, the S^D, standing apart best), which is the geometry stage 3
    clustered on: on three learned simulated datasets a picture of it puts an action's
    nearest dot in its own behavior 0.84-0.86 of the time, against 0.83 for plain D_a.
    Without, plain D_a. Returns the matrix and the gesture weight (None: not reweighed).
    """
    gest, verbal = action_distance_parts(model, indices, distance=distance, embedder=embedder)
    if reweigh and distance.combine == "sum":
        opens = trial_openings(model)[np.asarray(indices, dtype=np.int64)]
        d, weight = reweigh_by_opening(gest, verbal, opens)
        return d, weight
    return distance.combine_parts(gest, verbal), None
