"""The default preset's rules on top of the paper's two-stage clustering.

Each is switched on by a parameter of :class:`~backend.learning.clustering.TwoStageClustering`
(:func:`place_by_spoken_answer` and :func:`absorb_smallest_clusters`: of
:func:`~backend.learning.pipeline.learn_behavior_model`), whose notes say what it fixes and
what it was measured to gain: behaviors shared by every
skill (:func:`cross_skill_spread`), wordings read by their skill's use (:func:`worded_like`,
:func:`redelivered_openings`), stage-3 splits by trial order (:func:`split_by_opening`), the
gesture/words balance per skill (:func:`reweigh_by_opening`), skill merges the neighbour graph
holds apart (:func:`split_separated_merges`), small skills given to their nearest
(:func:`absorb_small_clusters`), one skill split by wizard joined (:func:`join_wizard_halves`),
trials moved to the skill they sit nearest (:func:`settle_trials`), praise-only trials placed
by the spoken answer (:func:`place_by_spoken_answer`), the median of several skill partitions
(:func:`median_partition`) and incidental motion pruned (:func:`prune_incidental_behaviors`).
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Sequence

import numpy as np
from sklearn.metrics import adjusted_rand_score, silhouette_score

from backend.learning.hac import linkage_tree, nearest_indices


def prune_incidental_behaviors(
    behavior_of_action: np.ndarray,
    skill_of_action: np.ndarray,
    trial_of_action: np.ndarray,
    *,
    silent: np.ndarray,
    min_share: float,
) -> np.ndarray:
    """Behavior labels with each all-``silent`` behavior seen in fewer than ``min_share`` of
    its skill's trials pruned (``-1``); the others renumbered ``0..m-1`` in their order."""
    out = np.asarray(behavior_of_action, dtype=np.int64).copy()
    trials_of_skill: dict[int, set[int]] = {}
    for s, k in zip(skill_of_action.tolist(), trial_of_action.tolist(), strict=True):
        if s >= 0:
            trials_of_skill.setdefault(s, set()).add(k)
    for b in np.unique(out[out >= 0]):
        members = np.flatnonzero(out == b)
        if not silent[members].all():
            continue
        s = int(skill_of_action[members[0]])
        seen = len(set(trial_of_action[members].tolist()))
        if seen < min_share * len(trials_of_skill.get(s, ())):
            out[members] = -1
    kept = np.unique(out[out >= 0])
    if not len(kept):  # nothing left (e.g. every skill was pruned)
        return np.full_like(out, -1)
    renumber = np.full(int(kept.max(initial=-1)) + 1, -1, dtype=np.int64)
    renumber[kept] = np.arange(len(kept))
    return np.where(out >= 0, renumber[np.maximum(out, 0)], -1)


def cross_skill_spread(
    distances: np.ndarray, skill_of_action: np.ndarray, *, n_neighbors: int | None = None
) -> np.ndarray:
    """Per action: the share of its ``k`` nearest actions (``k = round(sqrt(n))``) that lie in other
    skills. Near 1 for a skill-independent action (verbal praise), near 0 for an S^D or prompt."""
    n = len(distances)
    k = min(n - 1, n_neighbors or max(2, round(np.sqrt(n))))
    d = np.asarray(distances, dtype=np.float64).copy()
    np.fill_diagonal(d, np.inf)
    nearest = nearest_indices(d, k)
    foreign = skill_of_action[nearest] != skill_of_action[:, None]
    return foreign.mean(axis=1)


def foreign_skill_count(
    distances: np.ndarray, skill_of_action: np.ndarray, *, n_neighbors: int | None = None
) -> np.ndarray:
    """Per action: how many distinct other skills its ``k`` nearest actions come from."""
    n = len(distances)
    k = min(n - 1, n_neighbors or max(2, round(np.sqrt(n))))
    d = np.asarray(distances, dtype=np.float64).copy()
    np.fill_diagonal(d, np.inf)
    nearest = nearest_indices(d, k)
    out = np.zeros(n, dtype=np.int64)
    for i in range(n):
        nb = skill_of_action[nearest[i]]
        out[i] = len(set(nb[(nb != skill_of_action[i]) & (nb >= 0)].tolist()))
    return out


def _wording(phrase: str) -> str:
    """A phrase as a wording: case, punctuation and spacing aside (speech-to-text and typing
    differ in exactly those)."""
    return " ".join(re.sub(r"[^\w\s]", "", phrase.lower()).split())


def worded_like(
    phrases: Sequence[str | None],
    marked: np.ndarray,
    skill_of_action: np.ndarray,
    *,
    share: float = 0.0,
    respell: float | None = None,
    other_skills_share: float | None = None,
) -> np.ndarray:
    """Per action: worded exactly (case, punctuation and spacing aside) like marked actions of
    its own skill are: at least ``share`` of that wording's uses in the skill are marked (and at
    least one is); an action without a phrase, or outside any skill, only when it is marked.

    With ``respell`` (e.g. :data:`RESPELL_SIMILARITY`), an unmarked action whose wording the
    skill used only once is judged as the skill's most alike wording used more often, when
    their spelling is at least that alike (difflib's ratio): a wording heard once is most
    likely a recognition error of one the wizard uses ("what the am feeling").

    With ``marked`` the trial-opening actions and ``share=0``: a wizard words a skill's S^D
    from a few variants, again when an error correction re-delivers it mid-trial, and a
    prompt or a consequence never opens a trial; so an action worded like an opening of its
    skill is that skill's S^D wherever it comes. With the trial-ending actions and
    ``share=0.5``: a consequence ends its trial every time, a prompt only when the trial is
    given up after it.

    With ``other_skills_share``, a wording its own skill never marked is judged by its uses in
    all skills instead (marked in at least that share of them): sibling skills share S^D
    wordings ("how do i feel" for every emotion), and a variant a skill used only when
    re-delivering its S^D still opened trials of the others.
    """
    marked = np.asarray(marked, dtype=bool)
    out = marked.copy()
    skills = np.asarray(skill_of_action, dtype=np.int64)
    uses: dict[tuple[int, str], list[int]] = {}  # (skill, wording) -> [uses, marked uses]
    everywhere: dict[str, list[int]] = {}  # wording -> [uses, marked uses] over all skills
    keys: list[tuple[int, str] | None] = []
    for i, (p, s) in enumerate(zip(phrases, skills.tolist(), strict=True)):
        key = (s, _wording(p)) if p and s >= 0 else None
        keys.append(key)
        if key is not None:
            u = uses.setdefault(key, [0, 0])
            u[0] += 1
            u[1] += int(marked[i])
            g = everywhere.setdefault(key[1], [0, 0])
            g[0] += 1
            g[1] += int(marked[i])

    def judged(key: tuple[int, str]) -> bool:
        return uses[key][1] > 0 and uses[key][1] >= share * uses[key][0]

    often_heard: dict[int, list[tuple[int, str]]] = {}  # skill -> its wordings used twice or more
    for k, u in uses.items():
        if u[0] > 1:
            often_heard.setdefault(k[0], []).append(k)
    for i, key in enumerate(keys):
        if key is None:
            continue
        if respell is not None and uses[key][0] == 1 and not marked[i]:
            often = often_heard.get(key[0], [])
            ratios = [difflib.SequenceMatcher(None, key[1], k[1]).ratio() for k in often]
            if ratios and max(ratios) >= respell:
                key = often[int(np.argmax(ratios))]
        if other_skills_share is not None and uses[key][1] == 0:
            g = everywhere[key[1]]
            out[i] = g[1] > 0 and g[1] >= other_skills_share * g[0]
            continue
        out[i] = judged(key)  # a worded action is judged by its wording's uses
    return out


def redelivered_openings(
    distances: np.ndarray,
    skill_of_action: np.ndarray,
    *,
    openings: np.ndarray,
    prompts: np.ndarray,
    candidates: np.ndarray,
) -> np.ndarray:
    """Per action: a candidate whose nearest S^D-worded action of its skill (``openings``) is
    nearer in D_a than its nearest pressed prompt (``prompts``) of the skill.

    DTT's error correction re-delivers the S^D mid-trial, often in a wording heard only
    then, and a wording heard once says nothing about its role. Where the wizard's prompt
    button marks the skill's prompts, both roles have labelled examples in the skill: the
    nearest one (a member, not a mean: prompts are reworded and escalate) decides. A skill
    with fewer than two examples of either role marks nothing.

    That holds only where the button marks the prompts. Where the wizard presses it for
    some prompts only, the unpressed ones are prompts too and mostly lie nearest a pressed
    one: when no more than half of all the candidates judged lie nearer an S^D, nothing is
    marked.
    """
    out = np.zeros(len(distances), dtype=bool)
    judged = 0
    for s in np.unique(skill_of_action[skill_of_action >= 0]):
        own = skill_of_action == s
        sd, pr = np.flatnonzero(own & openings), np.flatnonzero(own & prompts)
        ask = np.flatnonzero(own & candidates)
        if len(sd) < 2 or len(pr) < 2 or len(ask) == 0:
            continue
        out[ask] = distances[np.ix_(ask, sd)].min(axis=1) < distances[np.ix_(ask, pr)].min(axis=1)
        judged += len(ask)
    return out if out.sum() > 0.5 * judged else np.zeros(len(distances), dtype=bool)


RESPELL_SIMILARITY = 0.8
"""Spelling alikeness (difflib's ratio) at which a wording heard once is taken for one heard
often: "what the am feeling" / "what am i feeling" 0.83, while a prompt and its S^D share
less ("the cow says moo" / "who says moo" 0.79)."""

SIBLING_OPENING_SHARE = 0.5
"""A wording its own skill never opened a trial with is an S^D when at least this share of its
uses in all skills open trials (:func:`worded_like`'s ``other_skills_share``): a prompt never
opens one, an S^D variant mostly does."""


def split_by_opening(
    distances: np.ndarray,
    labels: np.ndarray,
    opens: np.ndarray,
    *,
    alpha: float = 0.01,
    linkage_method: str = "average",
    max_rounds: int = 3,
) -> np.ndarray:
    """Split behavior clusters whose two halves differ in whether they open the trial.

    DTT fixes the order of a trial: it opens with the S^D, a prompt never opens it. A cluster
    holding the S^D and the prompt of a skill (same gesture, or similar words) has a top split
    of its own dendrogram that separates mostly-opening from never-opening actions; the split
    is made when Fisher's exact test on that 2x2 table (half x opens) rejects independence at
    ``alpha``. Position only validates a split the distances propose, so a re-delivered S^D
    (error correction) stays with the S^D it resembles.
    """
    from scipy.stats import fisher_exact

    labels = labels.copy()
    for _ in range(max_rounds):
        changed = False
        for c in range(int(labels.max(initial=-1)) + 1):
            m = np.flatnonzero(labels == c)
            if len(m) < 4 or opens[m].all() or not opens[m].any():
                continue
            tree = linkage_tree(distances[np.ix_(m, m)], method=linkage_method)
            # Every subtree of the cluster's dendrogram against the rest: the most
            # significant opening / non-opening split the distances offer.
            o = opens[m]
            n_open = int(o.sum())
            members = [[i] for i in range(len(m))]
            best_p, best = 1.0, None
            for row in tree[:-1]:
                node = members[int(row[0])] + members[int(row[1])]
                members.append(node)
                if len(m) - len(node) < 2:
                    continue
                k_open = int(o[node].sum())
                rest = len(m) - len(node)
                table = [[k_open, len(node) - k_open], [n_open - k_open, rest - n_open + k_open]]
                p_val = fisher_exact(table)[1]
                if p_val < best_p:
                    best_p, best = p_val, node
            if best is not None and best_p < alpha:
                labels[m[best]] = labels.max() + 1
                changed = True
        if not changed:
            break
    _, out = np.unique(labels, return_inverse=True)
    return out.astype(np.int64)


GESTURE_WEIGHTS = (0.1, 0.3, 1.0)
"""Relative weights of D_a's gesture part tried per skill by :func:`reweigh_by_opening`: the
words may be trusted more than eq. 4 says, never less. Within one skill the gesture mostly
repeats (the S^D's demonstration comes back in the prompt, in another style) while the words
change; upweighting it (x2, x4) let near-rest motion decide talk-only skills (manding's S^D
merged with its rewards) and cost behavior accuracy on the simulated datasets (0.801 with
this grid, 0.774 with 0.25..4)."""


def reweigh_by_opening(
    gesture_part: np.ndarray, verbal_part: np.ndarray, opens: np.ndarray
) -> tuple[np.ndarray, float]:
    """A skill's action distances with its modalities reweighed so the S^D stands apart.

    Which modality tells a skill's behaviors apart differs by skill: an imitation skill's S^D
    and prompts share the gesture (done in several styles) and differ in words; an emotion's
    differ in words too, a wh-question's only in words, an instruction's also in the prompt's
    demonstration. D_a weighs the modalities the same for every skill. DTT fixes one fact that
    tells which modality matters here: the S^D opens each trial and a prompt or consequence
    never does. The gesture part is weighed by the factor in :data:`GESTURE_WEIGHTS` under
    which the trial-opening actions are best separated from the others (silhouette of that
    two-group labelling), relative to the verbal part; the mixture keeps D_a's scale
    (weights normalised to sum to 2). Without both groups (two each), D_a is returned as is.
    Returns the matrix and the chosen factor.
    """
    base = gesture_part + verbal_part
    if opens.sum() < 2 or (~opens).sum() < 2:
        return base, 1.0
    best_w, best_s, best = 1.0, -np.inf, base
    for w in GESTURE_WEIGHTS:
        m = (w * gesture_part + verbal_part) * (2.0 / (1.0 + w))
        m = 0.5 * (m + m.T)
        np.fill_diagonal(m, 0.0)
        s = float(silhouette_score(m, opens.astype(np.int64), metric="precomputed"))
        if s > best_s + 1e-9:
            best_w, best_s, best = w, s, m
    return best, best_w


def split_separated_merges(
    tree: np.ndarray,
    affinities: Sequence[np.ndarray],
    n_clusters: int,
    *,
    max_ratio: float,
    min_size: int = 3,
) -> int:
    """A finer cut than ``n_clusters`` while the merges undone join clearly separate clusters.

    Going from ``k`` to ``k + 1`` clusters undoes one merge of ``tree``. That merge joined two
    clusters apart in a neighbour graph when their mean cross affinity is below ``max_ratio``
    times the smaller of their two mean within-cluster affinities (a skill's trials are each
    other's neighbours; two skills told apart by one cue, a gesture or a displayed emotion,
    have almost none in common, yet sit close in D_B, where the silhouette is judged, because
    all their other behaviors match). ``affinities``: one ``(n, n)`` matrix per view of the
    trials (e.g. the whole D_a's graph and its gesture part's); a merge is apart when any view
    holds it apart. Merges with a side smaller than ``min_size`` are passed over (the
    small-cluster rule judges those). Returns the count.
    """
    if not affinities:
        return n_clusters
    n = len(affinities[0])
    if n < 3 or len(tree) != n - 1:
        return n_clusters
    views = []
    for a in affinities:
        a = np.asarray(a, dtype=np.float64).copy()
        np.fill_diagonal(a, 0.0)
        views.append(a)
    # Members of both sides of every merge (tree order); ratios only where the walk needs them.
    members: dict[int, np.ndarray] = {i: np.array([i]) for i in range(n)}
    sides: list[tuple[np.ndarray, np.ndarray]] = []
    for j, (left, right, _, _) in enumerate(tree):
        ma, mb = members.pop(int(left)), members.pop(int(right))
        sides.append((ma, mb))
        members[n + j] = np.concatenate([ma, mb])

    def ratio(j: int) -> float | None:
        ma, mb = sides[j]
        if min(len(ma), len(mb)) < max(2, min_size):
            return None
        out = math.inf
        for a in views:
            within = min(a[np.ix_(m, m)].sum() / (len(m) * (len(m) - 1)) for m in (ma, mb))
            cross = float(a[np.ix_(ma, mb)].mean())
            out = min(out, cross / within if within > 0 else math.inf)
        return out

    k = best = n_clusters
    # The cut at k clusters undoes the last k - 1 merges; the next finer one undoes merge n - k - 1.
    while k < n:
        r = ratio(n - k - 1)
        if r is not None and r >= max_ratio:
            break
        k += 1
        if r is not None:
            best = k
    return best


def absorb_small_clusters(
    labels: np.ndarray, distances: np.ndarray, *, min_share: float
) -> np.ndarray:
    """Clusters smaller than ``min_share`` x the median cluster size give up their items: each
    joins the remaining cluster with the smallest mean distance to it. Labels ``0..k-1``."""
    lab = np.asarray(labels, dtype=np.int64)
    sizes = np.bincount(lab)
    small = sizes < min_share * float(np.median(sizes))
    if not small.any() or small.all():
        return lab
    d = 0.5 * (distances + distances.T)
    out = lab.copy()
    out[small[lab]] = _nearest_clusters(d, np.flatnonzero(small[lab]), lab, np.flatnonzero(~small))
    return np.unique(out, return_inverse=True)[1].astype(np.int64)


def absorb_smallest_clusters(
    labels: np.ndarray, distances: np.ndarray, *, n_clusters: int
) -> np.ndarray:
    """The smallest cluster (fewest items; the first of equal ones) gives up its items, each
    to the cluster with the smallest mean distance to it, until ``n_clusters`` remain. Items
    labelled ``-1`` count as clusters of one. Labels ``0..k-1``.

    The small-cluster rule (:func:`absorb_small_clusters`) taken to a count the therapist
    gave, where the data found more skills: the extra ones are mostly fragments split off a
    skill, while cutting the tree at the count merges whole skills that lie near.
    """
    lab = np.asarray(labels, dtype=np.int64).copy()
    alone = np.flatnonzero(lab < 0)
    lab[alone] = lab.max(initial=-1) + 1 + np.arange(len(alone))
    d = 0.5 * (distances + distances.T)
    while len(np.unique(lab)) > max(n_clusters, 1):
        ids, sizes = np.unique(lab, return_counts=True)
        smallest = ids[np.argmin(sizes)]
        items = np.flatnonzero(lab == smallest)
        lab[items] = _nearest_clusters(d, items, lab, ids[ids != smallest])
    return np.unique(lab, return_inverse=True)[1].astype(np.int64)


def _nearest_clusters(
    d: np.ndarray, items: np.ndarray, labels: np.ndarray, clusters: np.ndarray
) -> np.ndarray:
    """For each of ``items``, which of ``clusters`` has the smallest mean distance to it."""
    means = np.stack(
        [d[np.ix_(items, np.flatnonzero(labels == c))].mean(axis=1) for c in clusters], axis=1
    )
    return clusters[means.argmin(axis=1)]


def join_wizard_halves(
    labels: np.ndarray,
    views: Sequence[np.ndarray],
    wizard_of_item: Sequence[str] | np.ndarray,
    *,
    min_share: float = 0.8,
) -> np.ndarray:
    """Join the parts of a skill that several wizards taught, each in their own style.

    Every wizard teaches a protocol's skills, and a wizard's wording and gestures are their
    own, so one skill can come out as one cluster per wizard. A cluster's wizards are those
    holding more than ``1 - min_share`` of its items. Two clusters with no wizard in common
    are joined when each is the other's nearest such cluster (mean distance) in one of
    ``views`` (e.g. the skill graph and D_B; the first view's pairs go first, and a cluster
    joins one other a round). A wizard's own clusters are never candidates: their wording
    can bind two of the wizard's skills (imitation skills told apart by the gesture alone)
    closer than one skill's parts, worded by two wizards. Rounds repeat on the joined
    clusters until none joins: a skill three wizards taught joins in two, and two skills
    split by two wizards (a ring: A1 and B2 both nearest A2, which joins A1) in two.
    The rule only runs where the wizards share skills: at most half of the items lie in
    clusters of one wizard (where all do, each wizard taught skills of their own).
    Labels ``0..k-1``.
    """
    lab = np.asarray(labels, dtype=np.int64)
    wiz = np.asarray(wizard_of_item, dtype=str)
    k = int(lab.max(initial=-1)) + 1
    if k < 3 or len(set(wiz.tolist())) < 2:
        return lab
    sets = _cluster_wizards(lab, wiz, min_share=min_share)
    if np.array([len(w) == 1 for w in sets])[lab].mean() > 0.5:
        return lab
    out = lab
    while True:
        k = int(out.max(initial=-1)) + 1
        apart = np.array([[not (a & b) for b in sets] for a in sets], dtype=bool)
        onehot = np.zeros((len(out), k))
        onehot[np.arange(len(out)), out] = 1.0
        sizes = onehot.sum(axis=0)
        taken: set[int] = set()
        pairs: list[tuple[int, int]] = []
        # Mean distance between every two clusters, per view: M^T D M / (|a| |b|).
        betweens = [
            onehot.T @ (0.5 * (view + view.T)) @ onehot / np.outer(sizes, sizes) for view in views
        ]
        for between in betweens:
            between = between.copy()
            between[~apart] = np.inf  # clusters sharing a wizard
            np.fill_diagonal(between, np.inf)
            done = sorted(taken)
            between[done, :] = np.inf
            between[:, done] = np.inf
            nearest = between.argmin(axis=1)
            for a in range(k):
                b = int(nearest[a])
                if a < b and nearest[b] == a and np.isfinite(between[a, b]):
                    pairs.append((a, b))
                    taken |= {a, b}
        if not taken:
            return out
        pairs = _repair_pairs(pairs, betweens, apart)
        joined = out.copy()
        for a, b in pairs:
            joined[out == b] = a
        out = np.unique(joined, return_inverse=True)[1].astype(np.int64)
        sets = _cluster_wizards(out, wiz, min_share=min_share)


def _repair_pairs(
    pairs: list[tuple[int, int]], betweens: Sequence[np.ndarray], apart: np.ndarray
) -> list[tuple[int, int]]:
    """Swap partners between two joins where every view puts the swapped pairs nearer in sum.

    Mutual nearest pairs are taken one at a time: W1's wave may be nearest W2's touch-head
    (two people gesture differently; the wording "do this" is shared), so they join, and W1's
    touch-head and W2's wave are left to join each other, though the two right pairs were
    nearer in sum. Each swap lowers the summed distance, so the loop ends.
    """
    out = list(pairs)
    while (swap := _nearer_swap(out, betweens, apart)) is not None:
        i, j, x, y = swap
        out[i], out[j] = x, y
    return out


def _nearer_swap(
    pairs: list[tuple[int, int]], betweens: Sequence[np.ndarray], apart: np.ndarray
) -> tuple[int, int, tuple[int, int], tuple[int, int]] | None:
    """The first two pairs ``i``, ``j`` and their swapped partners ``x``, ``y`` that every
    view puts nearer in sum (both swaps are tried), or None."""
    for i, (a, b) in enumerate(pairs):
        for j in range(i + 1, len(pairs)):
            c, d = pairs[j]
            for x, y in (((a, d), (c, b)), ((a, c), (b, d))):
                if apart[x] and apart[y] and all(m[x] + m[y] < m[a, b] + m[c, d] for m in betweens):
                    return i, j, (min(x), max(x)), (min(y), max(y))
    return None


def _cluster_wizards(
    labels: np.ndarray, wizards: np.ndarray, *, min_share: float
) -> list[frozenset[str]]:
    """Per cluster, the wizards holding more than ``1 - min_share`` of its items (all its
    wizards when none does: a cluster spread over many wizards is theirs, not nobody's)."""
    out = []
    for c in range(int(labels.max(initial=-1)) + 1):
        names, counts = np.unique(wizards[labels == c], return_counts=True)
        keep = counts > (1.0 - min_share) * counts.sum()
        out.append(frozenset(str(n) for n in names[keep if keep.any() else counts > 0]))
    return out


SPOKEN_ANSWER_NEIGHBORS = 3
"""How many other trials' rewarded spoken answers must agree to place a praise-only trial."""


def place_by_spoken_answer(
    trial_skill: np.ndarray,
    answers: Sequence[np.ndarray | None],
    unplaced: np.ndarray,
    *,
    n_neighbors: int = SPOKEN_ANSWER_NEIGHBORS,
) -> np.ndarray:
    """Skills for the ``unplaced`` trials (praise only: the S^D went unrecorded) from the
    child's answer that the praise rewarded.

    Praise follows a right answer, and a right spoken answer names the skill ("a pilot",
    "the cow"), whoever taught it and in whatever words. ``answers[k]``: the unit meaning of
    the child's words before trial ``k``'s final consequence (``None``: silent). An unplaced
    trial that spoke moves to the skill where its ``n_neighbors`` nearest answers (cosine)
    among the placed trials all lie; a silent one, or one whose neighbours disagree, keeps
    its skill (a gesture is not used: imitation and instruction of one gesture share it).
    A trial alone in its skill keeps it (a given count stays whole). Returns a copy.
    """
    out = np.asarray(trial_skill, dtype=np.int64).copy()
    unplaced = np.asarray(unplaced, dtype=bool)
    placed = [
        (k, a) for k, a in enumerate(answers) if a is not None and out[k] >= 0 and not unplaced[k]
    ]
    if len(placed) < n_neighbors:
        return out
    bank = np.stack([a for _, a in placed])
    bank_skill = out[[k for k, _ in placed]]
    sizes = np.bincount(out[out >= 0])
    for k in np.flatnonzero(unplaced).tolist():
        answer = answers[k]
        if answer is None or out[k] < 0 or sizes[out[k]] < 2:
            continue
        nearest = np.argsort(-(bank @ answer), kind="stable")[:n_neighbors]
        voted = set(bank_skill[nearest].tolist())
        if len(voted) == 1:
            new = int(voted.pop())
            sizes[out[k]] -= 1
            sizes[new] += 1
            out[k] = new
    return out


def settle_trials(
    labels: np.ndarray, distances: np.ndarray, graph_distances: np.ndarray
) -> np.ndarray:
    """Move each trial the tree placed badly to the skill both views put it nearest.

    A dendrogram never undoes a merge, so a trial joined early to the wrong subtree stays
    there. Here every item's mean distance to each cluster (its own without itself) is read
    in both ``distances`` (D_B) and ``graph_distances`` (the neighbour graph the tree was
    built on); an item moves, all at once, only where both views put the same other cluster
    nearest. Singletons stay (the small-cluster rule judges those), and a cluster all of whose
    items would leave keeps them, so the count of clusters is unchanged. Labels ``0..k-1``.
    """
    lab = np.asarray(labels, dtype=np.int64)
    k = int(lab.max(initial=-1)) + 1
    if k < 2:
        return lab
    onehot = np.zeros((len(lab), k))
    onehot[np.arange(len(lab)), lab] = 1.0
    sizes = onehot.sum(axis=0)
    nearest = []
    for d in (distances, graph_distances):
        d = 0.5 * (d + d.T)
        sums = d @ onehot  # the diagonal is 0, so an item adds nothing to its own cluster
        counts = sizes[None, :] - onehot
        means = np.where(counts > 0, sums / np.maximum(counts, 1), np.inf)
        nearest.append(means.argmin(axis=1))
    move = (nearest[0] == nearest[1]) & (nearest[0] != lab)
    # Moves never empty a cluster (a singleton stays): the count stays the cut's (or the
    # therapist's).
    emptied = np.bincount(lab[move], minlength=k) == sizes
    move &= ~emptied[lab]
    return np.where(move, nearest[0], lab)


def median_partition(partitions: Sequence[np.ndarray]) -> int:
    """Index of the partition with the highest summed adjusted Rand index to the others
    (the first of equals): the one the others agree with most."""
    if len(partitions) < 3:
        return 0
    labs = [np.asarray(p, dtype=np.int64) for p in partitions]
    agreement = [
        sum(adjusted_rand_score(a, b) for j, b in enumerate(labs) if j != i)
        for i, a in enumerate(labs)
    ]
    return int(np.argmax(np.round(agreement, 12)))
