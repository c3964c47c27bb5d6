"""Hierarchical clustering of actions and trials: the building blocks of the two-stage
clustering (paper §IV-C 2-3), which :mod:`backend.learning.clustering` puts together.

* Dendrograms: :func:`linkage_tree` (HAC on a square distance matrix), :func:`labels_at`.
* The behavior distance D_b (:func:`behavior_distances`: the mean D_a over all pairs of two
  behaviors' actions) and the behavior-set distance D_B (:func:`behavior_set_distance`: the
  min-cost one-to-one assignment of behaviors, Hungarian algorithm, divided by ``min(|B1|,
  |B2|)``); the default preset's symmetric variant, :func:`chamfer_set_distance`.
* Neighbour graphs of a distance matrix, which the default builds the skill tree on:
  :func:`shared_neighbor_distances`, :func:`skill_graph_distances`,
  :func:`action_neighbor_trial_distances`.

Where to cut each dendrogram is chosen from the data (:func:`choose_cut`), per level:

``"otsu"``
    Otsu's threshold on the dendrogram's merge heights (the rule the ``paper`` preset uses for
    the constants the paper leaves open).
``"silhouette"``
    the cut (number of clusters) with the highest mean silhouette on the distance matrix: the
    partition whose members are closest to their own cluster relative to the next one. Used
    by the default for skills and behaviors.
``"threshold"``
    an explicit height; ``"n_clusters"``: an explicit count.

Silhouette cuts make no split scoring 0.25 or less (Kaufman & Rousseeuw's "no substantial
structure").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import sparse
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import squareform

from backend.learning.segmentation import otsu_threshold


def linkage_tree(distances: np.ndarray, *, method: str = "average") -> np.ndarray:
    """The scipy linkage matrix of HAC on a square distance matrix (``(n - 1, 4)``; empty if n < 2)."""
    n = len(distances)
    if n < 2:
        return np.zeros((0, 4))
    d = np.asarray(distances, dtype=np.float64)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    return linkage(squareform(np.maximum(d, 0.0), checks=False), method=method)


def labels_at(
    tree: np.ndarray, n: int, *, threshold: float | None = None, n_clusters: int | None = None
) -> np.ndarray:
    """Cluster labels ``0..k-1`` from a linkage tree cut at a height or into a number of clusters."""
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    if n_clusters is not None:
        raw = fcluster(tree, t=max(1, min(n_clusters, n)), criterion="maxclust")
    elif threshold is not None:
        raw = fcluster(tree, t=float(threshold), criterion="distance")
    else:
        raise ValueError("labels_at needs a threshold or n_clusters")
    _, out = np.unique(raw, return_inverse=True)
    return out.astype(np.int64)


MIN_SILHOUETTE = 0.25
"""Kaufman & Rousseeuw (1990): a mean silhouette at or below 0.25 means no substantial
structure, so a split that scores less is not made."""
CUT_RULES = ("otsu", "silhouette", "threshold", "n_clusters")
# scipy's linkage methods (ward, centroid and median assume Euclidean distances).
LINKAGES = ("average", "complete", "single", "weighted", "ward", "centroid", "median")


def silhouette_cut(
    distances: np.ndarray | Sequence[np.ndarray],
    tree: np.ndarray,
    *,
    max_clusters: int | None = None,
    min_silhouette: float = MIN_SILHOUETTE,
    tolerance_se: float = 0.0,
) -> tuple[int, float]:
    """The number of clusters (2..max) whose HAC cut has the highest mean silhouette, and that score.

    ``distances`` may be several matrices over the same items: the score of a cut is then the
    mean of its silhouettes on each (a cut must hold in every geometry).
    ``tolerance_se`` > 0: the finest cut whose mean silhouette is within that many standard
    errors (of the best cut's per-item silhouettes) of the best one, for data where a cluster
    merged by mistake costs more than one split by mistake.
    Returns ``(1, 0.0)`` when no cut into two or more clusters reaches ``min_silhouette``
    (one cluster explains the data: splitting noise would only cost repairs).
    """
    mats = [distances] if isinstance(distances, np.ndarray) else list(distances)
    n = len(mats[0])
    if n < 3:
        return 1, 0.0
    hi = min(n - 1, max_clusters or n - 1)
    best_k, best_s = 1, 0.0
    sym = []
    for m in mats:
        d = 0.5 * (m + m.T)
        np.fill_diagonal(d, 0.0)
        sym.append(d)
    scorers = [_NestedSilhouette(d) for d in sym]
    scores: dict[int, float] = {}
    best_items = np.zeros(n)  # per-item silhouettes of the best cut (its standard error)
    for k in range(2, hi + 1):
        lab = labels_at(tree, n, n_clusters=k)
        if len(np.unique(lab)) < 2:
            continue
        per_item = np.mean([score.items(lab) for score in scorers], axis=0)
        scores[k] = float(per_item.mean())
        if scores[k] > best_s:
            best_k, best_s, best_items = k, scores[k], per_item
    if best_s <= min_silhouette:
        return 1, 0.0
    if tolerance_se > 0:
        se = float(best_items.std()) / math.sqrt(n)
        near = [
            k for k, v in scores.items() if v >= best_s - tolerance_se * se and v > min_silhouette
        ]
        best_k = max(near)
        best_s = scores[best_k]
    return best_k, best_s


class _NestedSilhouette:
    """Mean silhouette (sklearn's definition) of the cuts of one dendrogram, one after another.

    The cuts of a tree are nested, so going from k to k + 1 clusters splits one cluster: the
    per-item distance sums to each cluster are kept by cluster (its smallest member and size
    name it within nested partitions) and only the two new clusters' sums are computed: a cut
    costs O(n k) instead of O(n^2) (the 10x scaling run spent 20 s in sklearn's silhouette).
    """

    def __init__(self, distances: np.ndarray) -> None:
        self.d = distances
        self.sums: dict[tuple[int, int], np.ndarray] = {}

    def __call__(self, labels: np.ndarray) -> float:
        return float(self.items(labels).mean())

    def items(self, labels: np.ndarray) -> np.ndarray:
        """Per item, its silhouette under ``labels``."""
        n = len(labels)
        order = np.argsort(labels, kind="stable")
        bounds = np.flatnonzero(np.diff(labels[order])) + 1
        groups = np.split(order, bounds)
        keys = [(int(g.min()), len(g)) for g in groups]
        cols = []
        for key, g in zip(keys, groups, strict=True):
            col = self.sums.get(key)
            if col is None:
                col = self.d[:, g].sum(axis=1)
                self.sums[key] = col
            cols.append(col)
        self.sums = {key: self.sums[key] for key in keys}  # keep the current partition only
        sizes = np.array([len(g) for g in groups], dtype=np.float64)
        own = np.empty(n, dtype=np.int64)
        for c, g in enumerate(groups):
            own[g] = c
        totals = np.stack(cols, axis=1)  # (n, k): item's summed distance to each cluster
        rows = np.arange(n)
        own_size = sizes[own]
        a = np.where(own_size > 1, totals[rows, own] / np.maximum(own_size - 1, 1), 0.0)
        means = totals / sizes[None, :]
        means[rows, own] = np.inf
        b = means.min(axis=1)
        denom = np.maximum(a, b)
        with np.errstate(invalid="ignore", divide="ignore"):
            sil = np.where((own_size > 1) & (denom > 0), (b - a) / denom, 0.0)
        return sil


def choose_cut(
    distances: np.ndarray,
    tree: np.ndarray,
    *,
    rule: str,
    threshold: float | None = None,
    n_clusters: int | None = None,
    max_clusters: int | None = None,
    score_distances: np.ndarray | Sequence[np.ndarray] | None = None,
    tolerance_se: float = 0.0,
    min_silhouette: float = MIN_SILHOUETTE,
) -> np.ndarray:
    """Cluster labels for one dendrogram by ``rule`` (see the module docstring).

    ``score_distances``: the matrix the silhouette is computed on, when the tree was built on
    a transformed one (shared-neighbour distances build the tree; the silhouette of the cut is
    judged on the original distances). ``tolerance_se``: see :func:`silhouette_cut`.
    """
    n = len(distances)
    if n < 2:
        return np.zeros(n, dtype=np.int64)
    if rule == "n_clusters":
        return labels_at(tree, n, n_clusters=int(n_clusters or 1))
    if rule == "threshold":
        return labels_at(tree, n, threshold=threshold)  # which refuses None
    if rule == "otsu":
        return labels_at(tree, n, threshold=otsu_threshold(tree[:, 2]) if len(tree) > 1 else np.inf)
    if rule == "silhouette":
        k, _ = silhouette_cut(
            distances if score_distances is None else score_distances,
            tree,
            max_clusters=max_clusters,
            tolerance_se=tolerance_se,
            min_silhouette=min_silhouette,
        )
        return labels_at(tree, n, n_clusters=k)
    raise ValueError(f"unknown cut rule {rule!r} (otsu, silhouette, threshold, n_clusters)")


def nearest_indices(distances: np.ndarray, k: int) -> np.ndarray:
    """Per row, the columns of its ``k`` smallest values, nearest first, ties by column: the
    first ``k`` of a stable argsort, in O(n) a row instead of a sort's O(n log n) (a D_a of
    10x the data has 4,600 actions a row, and four rules ask for its neighbours)."""
    d = np.asarray(distances, dtype=np.float64)
    n = d.shape[1]
    k = min(k, n)
    if k <= 0:
        return np.zeros((len(d), 0), dtype=np.int64)
    if k == n:
        return np.argsort(d, axis=1, kind="stable")
    kth = np.partition(d, k - 1, axis=1)[:, k - 1 : k]
    # Every value up to the k-th smallest is a candidate (ties at the boundary included).
    rows, cols = np.nonzero(d <= kth)
    order = np.lexsort((cols, d[rows, cols], rows))
    rows, cols = rows[order], cols[order]
    start = np.searchsorted(rows, np.arange(len(d)))
    return cols[start[:, None] + np.arange(k)[None, :]]


def shared_neighbor_distances(
    distances: np.ndarray, *, n_neighbors: int | None = None
) -> np.ndarray:
    """Shared-nearest-neighbour distance: ``1 - |kNN(i) & kNN(j)| / k`` (Jarvis & Patrick, 1973).

    Two items are close when their neighbourhoods overlap, whatever the local density: a
    class whose members vary a lot (praise wording, a gesture done three ways) stays one
    cluster as long as its members are each other's neighbours. ``k`` defaults to
    ``round(sqrt(n))``, the usual rule for neighbourhood sizes.
    """
    n = len(distances)
    if n < 3:
        return np.asarray(distances, dtype=np.float64).copy()
    k = n_neighbors or max(2, round(np.sqrt(n)))
    k = min(k, n - 1)
    d = np.asarray(distances, dtype=np.float64).copy()
    np.fill_diagonal(d, -np.inf)  # each item is its own first neighbour
    nearest = nearest_indices(d, k + 1)
    member = np.zeros((n, n))
    np.put_along_axis(member, nearest, 1.0, axis=1)
    out = 1.0 - (member @ member.T) / (k + 1)
    np.fill_diagonal(out, 0.0)
    return out


def skill_graph_distances(
    distances: np.ndarray, *, n_neighbors: int | str | None = None
) -> np.ndarray:
    """Shared-neighbour distances for the skill tree.

    ``n_neighbors``: an int, ``None`` (``round(sqrt(n))``) or ``"multiscale"``: the mean of the
    SNN distances over every neighbourhood size from 4 to ``round(sqrt(n))``. One size is a
    guess at the cluster size (with ``sqrt(n)`` trials per skill a neighbourhood must spill
    into other skills); averaging over the range needs no such guess.
    """
    n = len(distances)
    if n_neighbors == "multiscale":
        hi = max(4, round(np.sqrt(n)))
        ks = range(min(4, hi), hi + 1)
        return np.mean([shared_neighbor_distances(distances, n_neighbors=k) for k in ks], axis=0)
    if isinstance(n_neighbors, str):
        raise ValueError(f"n_neighbors must be an int, None or 'multiscale', got {n_neighbors!r}")
    return shared_neighbor_distances(distances, n_neighbors=n_neighbors)


def action_neighbor_trial_distances(
    distances: np.ndarray,
    trial_of_action: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    n_neighbors: Sequence[int] | None = None,
) -> np.ndarray:
    """Trial distances from where each action's nearest actions in other trials lie.

    A skill's gesture or wording comes in several styles, so two trials of one skill can be
    far apart on average (D_B) while every action still has same-skill actions among its
    nearest neighbours (1-NN of actions is far more reliable than mean distances). Here trial
    ``t``'s affinity to trial ``u`` is the weighted share of ``t``'s actions' ``k`` nearest
    actions (outside ``t``) that lie in ``u`` (weights: e.g. the S^D counts more), averaged
    over ``k`` in ``n_neighbors`` (default 3 .. max(3, round(sqrt(K) / 1.5)) for K trials, so
    no single neighbourhood size is assumed), symmetrised; distance = 1 - affinity / max.
    Returns ``(K, K)``.
    """
    d = np.asarray(distances, dtype=np.float64).copy()
    owner = np.asarray(trial_of_action, dtype=np.int64)
    n = len(d)
    k_trials = int(owner.max(initial=-1)) + 1
    if n < 2 or k_trials < 2:
        return np.zeros((k_trials, k_trials))
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    d[owner[:, None] == owner[None, :]] = np.inf  # neighbours come from other trials
    foreign = n - np.bincount(owner, minlength=k_trials)[owner]  # actions outside own trial
    ks = list(n_neighbors or range(3, max(3, round(np.sqrt(k_trials) / 1.5)) + 1))
    order = nearest_indices(d, max(ks))
    affinity = np.zeros((k_trials, k_trials))
    for k in ks:
        kk = np.minimum(k, foreign)  # an action has at most that many foreign neighbours
        for j in range(k):
            take = j < kk
            np.add.at(
                affinity,
                (owner[take], owner[order[take, j]]),
                w[take] / np.maximum(kk[take], 1),
            )
    total = np.bincount(owner, weights=w, minlength=k_trials)
    affinity /= np.maximum(total, 1e-12)[:, None] * len(ks)
    affinity = 0.5 * (affinity + affinity.T)
    top = affinity.max()
    out = 1.0 - affinity / top if top > 0 else np.ones_like(affinity)
    np.fill_diagonal(out, 0.0)
    return out


def behavior_distances(distances: np.ndarray, behaviors: Sequence[np.ndarray]) -> np.ndarray:
    """D_b between every two behaviors: the mean D_a over all pairs of their actions.

    ``behaviors`` holds each behavior's action indices into ``distances`` (square D_a);
    returns ``(len(behaviors), len(behaviors))``."""
    n_b = len(behaviors)
    if not n_b:
        return np.zeros((0, 0))
    # Mean over member pairs via a membership matrix: M D M^T / (|a| |b|).
    rows = np.concatenate([np.full(len(b), i) for i, b in enumerate(behaviors)])
    cols = np.concatenate(behaviors)
    vals = np.concatenate([np.full(len(b), 1.0 / len(b)) for b in behaviors])
    m = sparse.csr_matrix((vals, (rows, cols)), shape=(n_b, len(distances)))
    return np.asarray((m @ (m @ distances).T).T)


def behavior_set_distance(
    behavior_distances: np.ndarray,
    *,
    weights_a: np.ndarray | None = None,
    weights_b: np.ndarray | None = None,
) -> float:
    """D_B: Hungarian min-cost assignment on the ``(|B1|, |B2|)`` D_b matrix over ``min(|B1|, |B2|)``.

    With weights, the matched pairs' D_b are averaged with weight ``(w_a + w_b) / 2`` instead
    (the assignment itself stays the min-cost one); zero total weight falls back to the mean.
    """
    if behavior_distances.size == 0:
        return 0.0
    rows, cols = linear_sum_assignment(behavior_distances)
    cost = behavior_distances[rows, cols]
    if weights_a is None or weights_b is None:
        return float(cost.sum() / min(behavior_distances.shape))
    w = 0.5 * (weights_a[rows] + weights_b[cols])
    if w.sum() <= 0:
        return float(cost.mean())
    return float((w * cost).sum() / w.sum())


def chamfer_set_distance(
    behavior_distances: np.ndarray, *, weights_a: np.ndarray, weights_b: np.ndarray
) -> float:
    """Symmetric weighted mean of each behavior's best match in the other set.

    Unlike the min-size-normalised assignment, every behavior of both sets is accounted for,
    so a trial with one generic behavior cannot sit close to every other trial (a hub).
    """
    wa = (
        weights_a / weights_a.sum()
        if weights_a.sum() > 0
        else np.full(len(weights_a), 1 / len(weights_a))
    )
    wb = (
        weights_b / weights_b.sum()
        if weights_b.sum() > 0
        else np.full(len(weights_b), 1 / len(weights_b))
    )
    return float(0.5 * (wa @ behavior_distances.min(axis=1) + wb @ behavior_distances.min(axis=0)))


def chamfer_matrix(db: np.ndarray, weights: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """:func:`chamfer_set_distance` between all trials at once (behaviors grouped by trial)."""
    k = len(offsets) - 1
    out = np.full((k, k), np.inf)
    nonempty = np.flatnonzero(np.diff(offsets) > 0)
    if len(nonempty) == 0:
        return np.zeros((k, k))
    starts = offsets[nonempty]
    # best[i, t]: distance of behavior i to its best match in (non-empty) trial t.
    best = np.minimum.reduceat(db, starts, axis=1)
    w = np.where(weights > 0, weights, 0.0)
    sums = np.add.reduceat(w, starts)
    counts = np.diff(offsets)[nonempty]
    w_norm = np.where(
        np.repeat(sums, counts) > 0,
        w / np.repeat(np.where(sums > 0, sums, 1.0), counts),
        1.0 / np.repeat(counts, counts),
    )
    one_way = np.add.reduceat(w_norm[:, None] * best, starts, axis=0)  # (trials a, trials b)
    sub = 0.5 * (one_way + one_way.T)
    out[np.ix_(nonempty, nonempty)] = sub
    empty = np.flatnonzero(np.diff(offsets) == 0)
    out[np.ix_(empty, empty)] = 0.0
    np.fill_diagonal(out, 0.0)
    return out
