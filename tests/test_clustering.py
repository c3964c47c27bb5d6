"""Two-stage clustering (paper §IV-C) and learn_behavior_model end to end."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from backend.demonstrations.bundle import Event
from backend.learning.clustering import TwoStageClustering
from backend.learning.distance import ActionDistance, mirror_arms
from backend.learning.hac import (
    action_neighbor_trial_distances,
    behavior_distances,
    behavior_set_distance,
    chamfer_set_distance,
    choose_cut,
    labels_at,
    linkage_tree,
    nearest_indices,
    shared_neighbor_distances,
    skill_graph_distances,
)
from backend.learning.metrics import score_clustering
from backend.learning.pipeline import PRESETS, LearningParams, learn_behavior_model
from backend.learning.recordings import PRUNED, Action, TrialRecording, trial_recordings
from backend.learning.refinements import (
    GESTURE_WEIGHTS,
    median_partition,
    prune_incidental_behaviors,
    redelivered_openings,
    reweigh_by_opening,
    split_by_opening,
    worded_like,
)
from tests.learning_fixtures import bump, make_trial, word_by_word


def test_behavior_distances_are_the_mean_over_member_pairs() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(9, 3))
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    behaviors = [np.array([0, 4]), np.array([1]), np.array([2, 3, 7, 8]), np.array([5, 6])]
    got = behavior_distances(d, behaviors)
    for i, a in enumerate(behaviors):
        for j, b in enumerate(behaviors):
            assert got[i, j] == pytest.approx(d[np.ix_(a, b)].mean())
    assert behavior_distances(d, []).shape == (0, 0)


def test_behavior_set_distance_is_min_cost_assignment_over_the_smaller_set() -> None:
    db = np.array([[0.1, 0.9, 0.8], [0.7, 0.2, 0.6]])
    assert behavior_set_distance(db) == pytest.approx((0.1 + 0.2) / 2)
    # The assignment is one-to-one: both rows cannot take the cheapest column.
    db2 = np.array([[0.1, 0.3], [0.1, 0.9]])
    assert behavior_set_distance(db2) == pytest.approx((0.3 + 0.1) / 2)
    w = behavior_set_distance(
        db, weights_a=np.array([3.0, 1.0]), weights_b=np.array([3.0, 1.0, 1.0])
    )
    assert w == pytest.approx((3.0 * 0.1 + 1.0 * 0.2) / 4.0)
    ch = chamfer_set_distance(db, weights_a=np.ones(2), weights_b=np.ones(3))
    assert ch == pytest.approx(0.5 * ((0.1 + 0.2) / 2 + (0.1 + 0.2 + 0.6) / 3))


def test_cuts() -> None:
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(c, 0.05, size=(10, 2)) for c in ((0, 0), (3, 0), (0, 3))])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    truth = np.repeat([0, 1, 2], 10)
    tree = linkage_tree(d)
    for rule in ("silhouette", "otsu"):
        assert adjusted_rand_score(truth, choose_cut(d, tree, rule=rule)) == 1.0
    assert len(set(choose_cut(d, tree, rule="n_clusters", n_clusters=2))) == 2
    assert len(set(choose_cut(d, tree, rule="threshold", threshold=100.0))) == 1
    snn = shared_neighbor_distances(d)
    assert np.allclose(snn, snn.T) and snn.min() >= 0 and snn.max() <= 1
    # The shared-neighbour tree, its cut judged by the silhouette on the original distances.
    lab = choose_cut(snn, linkage_tree(snn), rule="silhouette", score_distances=d)
    assert adjusted_rand_score(truth, lab) == 1.0


def test_silhouettes_along_a_tree_equal_sklearns() -> None:
    from sklearn.metrics import silhouette_score

    from backend.learning.hac import _NestedSilhouette

    rng = np.random.default_rng(7)
    pts = np.concatenate([rng.normal(c, 0.4, size=(25, 2)) for c in ((0, 0), (3, 0), (0, 3))])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    tree, score = linkage_tree(d), _NestedSilhouette(d)
    for k in range(2, 40):  # in order, as silhouette_cut asks, singletons included
        lab = labels_at(tree, len(d), n_clusters=k)
        assert score(lab) == pytest.approx(silhouette_score(d, lab, metric="precomputed"))


def test_silhouette_tolerance_takes_the_finest_cut_it_cannot_tell_apart() -> None:
    from backend.learning.hac import silhouette_cut

    rng = np.random.default_rng(3)
    # Two pairs of blobs: merging each pair scores 0.728, the four blobs 0.724.
    centres = ((0, 0), (2.75, 0), (0, 6), (2.75, 6))
    pts = np.concatenate([rng.normal(c, 0.4, size=(30, 2)) for c in centres])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    tree = linkage_tree(d)
    assert silhouette_cut(d, tree)[0] == 2
    assert silhouette_cut(d, tree, tolerance_se=1.0)[0] == 4  # within one standard error
    lab = choose_cut(d, tree, rule="silhouette", tolerance_se=1.0)
    assert adjusted_rand_score(np.repeat([0, 1, 2, 3], 30), lab) == 1.0
    # Clear structure is not over-split: three well-apart blobs stay three.
    far = np.concatenate([rng.normal(c, 0.3, size=(30, 2)) for c in ((0, 0), (5, 0), (0, 5))])
    df = np.linalg.norm(far[:, None] - far[None], axis=2)
    assert silhouette_cut(df, linkage_tree(df), tolerance_se=1.0)[0] == 3


def test_small_clusters_join_their_nearest() -> None:
    from backend.learning.refinements import absorb_small_clusters

    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(c, 0.3, size=(12, 2)) for c in ((0, 0), (5, 0), (0, 5))])
    pts = np.vstack([pts, [[4.6, 0.2], [4.8, -0.3]]])  # two odd items near the second blob
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    labels = np.r_[np.repeat([0, 1, 2], 12), [3, 3]]
    out = absorb_small_clusters(labels, d, min_share=0.5)
    assert out.max() == 2 and (out[-2:] == out[12]).all()  # joined the blob they lie by
    assert (out[:36] == labels[:36]).all()
    # Clusters of similar size are left alone.
    assert (absorb_small_clusters(labels[:36], d[:36, :36], min_share=0.5) == labels[:36]).all()


def test_a_trial_moves_only_where_both_views_put_it_in_another_skill() -> None:
    from backend.learning.refinements import settle_trials

    rng = np.random.default_rng(5)
    pts = np.concatenate([rng.normal(c, 0.3, size=(10, 2)) for c in ((0, 0), (5, 0), (0, 5))])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    truth = np.repeat([0, 1, 2], 10)
    labels = truth.copy()
    labels[[3, 14]] = [1, 2]  # two trials the tree put in the wrong skill
    # Both views agree: both trials go back.
    assert (settle_trials(labels, d, d) == truth).all()
    # The graph holds trial 3 in its wrong skill (it lies among skill 1 there): it stays.
    graph = d.copy()
    graph[3, truth == 1] = graph[truth == 1, 3] = 0.1
    out = settle_trials(labels, d, graph)
    assert (
        out[3] == 1
        and out[14] == 1
        and (np.delete(out, [3, 14]) == np.delete(truth, [3, 14])).all()
    )
    # A trial alone in its cluster stays (the small-cluster rule judges those).
    alone = truth.copy()
    alone[0] = 3
    assert settle_trials(alone, d, d)[0] == 3
    # A cluster all of whose trials would leave keeps them: the count is the cut's.
    pair = truth.copy()
    pair[[0, 1]] = 3
    out = settle_trials(pair, d, d)
    assert out[0] == out[1] == 3 and len(set(out.tolist())) == 4


def test_a_skill_cut_in_two_by_its_two_wizards_is_joined() -> None:
    from backend.learning.refinements import join_wizard_halves

    # Four skills taught by wizards W1 and W2 (6 trials each). Skill 3 came out as two
    # clusters, one per wizard (3: W1's, 4: W2's), lying nearer each other than any other.
    rng = np.random.default_rng(6)
    centres = [(0, 0), (9, 0), (0, 9), (9, 9), (10.5, 9)]
    pts = np.concatenate(
        [rng.normal(c, 0.3, size=(n, 2)) for c, n in zip(centres, [12, 12, 12, 6, 6], strict=True)]
    )
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    labels = np.repeat([0, 1, 2, 3, 4], [12, 12, 12, 6, 6])
    wizards = np.array((["W1", "W2"] * 6) * 3 + ["W1"] * 6 + ["W2"] * 6)
    out = join_wizard_halves(labels, [d], wizards)
    assert (out == np.minimum(labels, 3)).all()
    # One wizard's two clusters stay apart: the same wizard's style cannot explain a split.
    same = wizards.copy()
    same[-6:] = "W1"
    assert (join_wizard_halves(labels, [d], same) == labels).all()
    # Where every cluster is one wizard's, each wizard taught skills of their own: no joins.
    own = np.where(labels < 2, "W1", "W2")
    own[labels == 3] = "W1"
    assert (join_wizard_halves(labels, [d], own) == labels).all()
    # One wizard everywhere: nothing to join.
    assert (join_wizard_halves(labels, [d], ["W1"] * len(labels)) == labels).all()
    with pytest.raises(ValueError, match="wizards holds 2 entries, one per trial"):
        TwoStageClustering().fit(np.zeros((3, 3)), [0, 1, 2], wizards=["W1", "W2"])


def _point_clusters(
    centres: list[tuple[float, float]], sizes: list[int], *, sd: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Distances between points drawn around ``centres`` (``sizes`` each), and their labels."""
    pts = np.concatenate(
        [rng.normal(c, sd, size=(n, 2)) for c, n in zip(centres, sizes, strict=True)]
    )
    return np.linalg.norm(pts[:, None] - pts[None], axis=2), np.repeat(np.arange(len(sizes)), sizes)


def test_a_wizards_own_wording_does_not_hide_a_skills_other_half() -> None:
    from backend.learning.refinements import join_wizard_halves

    # Two imitation skills A and B, told apart by gesture (x), each taught by W1 and W2 in
    # their own words (y): W1's A and B lie nearer each other than A's two halves do, but
    # across wizards each half's nearest is its own skill's other half.
    rng = np.random.default_rng(2)
    centres = [(0, 0), (20, 0), (0, 20), (3, 5), (5, 5), (3, 9), (5, 9)]
    sizes = [12, 12, 12, 6, 6, 6, 6]  # three shared skills, then A1, B1 (W1), A2, B2 (W2)
    d, labels = _point_clusters(centres, sizes, sd=0.3, rng=rng)
    wizards = np.array((["W1", "W2"] * 6) * 3 + ["W1"] * 12 + ["W2"] * 12)
    out = join_wizard_halves(labels, [d], wizards)
    # A1 joins A2, B1 joins B2: five skills.
    assert len(set(out.tolist())) == 5
    assert out[labels == 3][0] == out[labels == 5][0] != out[labels == 4][0] == out[labels == 6][0]


def test_nearest_indices_are_a_stable_argsorts_first_k() -> None:
    rng = np.random.default_rng(3)
    d = rng.integers(0, 6, size=(40, 50)).astype(float)  # many ties
    d[rng.random(d.shape) < 0.2] = np.inf
    d[0] = np.inf  # a row with no finite value
    d[1, :3] = -np.inf
    for k in (1, 5, 17, 49, 50, 80):
        expected = np.argsort(d, axis=1, kind="stable")[:, :k]
        np.testing.assert_array_equal(nearest_indices(d, k), expected)
    assert nearest_indices(d, 0).shape == (40, 0)


def test_median_partition_is_the_one_the_others_agree_with_most() -> None:
    a = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2])
    b = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1])  # a's first two skills merged
    c = np.array([0, 0, 0, 1, 1, 1, 2, 2, 1])  # a with one trial moved
    assert median_partition([b, a, c]) == 1
    assert median_partition([a, b, b]) == 1
    assert median_partition([a, a, a]) == 0  # equals: the first
    assert median_partition([b, a]) == 0  # two cannot outvote each other


def test_skills_come_from_the_partition_d_a_and_its_variants_agree_on() -> None:
    # Three skills of four two-action trials; D_a merges the first two, both variants hold
    # them apart.
    skill_of_trial = np.repeat([0, 1, 2], 4)
    trial_of_action = np.repeat(np.arange(12), 2)
    skill_of_action = skill_of_trial[trial_of_action]
    merged = np.where(skill_of_action == 2, 1, 0)
    d = np.where(merged[:, None] == merged[None, :], 0.1, 1.0)
    np.fill_diagonal(d, 0.0)
    apart = np.where(skill_of_action[:, None] == skill_of_action[None, :], 0.1, 1.0)
    np.fill_diagonal(apart, 0.0)
    clus = LearningParams().clustering()
    alone = LearningParams().clustering().fit(d, trial_of_action)
    assert len(set(alone.trial_skill_.tolist())) == 2
    view = clus.skill_partition(apart, trial_of_action)
    assert adjusted_rand_score(view, skill_of_trial) == 1.0
    clus.fit(d, trial_of_action, skill_partitions=[view, view.copy()])
    assert clus.skill_partition_ == 1
    assert adjusted_rand_score(clus.trial_skill_, skill_of_trial) == 1.0
    # Finding a variant's partition leaves the fitted model alone.
    before = clus.skill_distances_.copy()
    clus.skill_partition(d, trial_of_action)
    np.testing.assert_array_equal(clus.skill_distances_, before)


def test_silhouette_cut_splits_only_above_its_bar() -> None:
    from backend.learning.hac import silhouette_cut

    rng = np.random.default_rng(4)
    # Two groups whose cut scores a silhouette around 0.5: "reasonable", not "strong".
    x = np.concatenate([rng.normal(0, 0.5, 20), rng.normal(2.2, 0.5, 20)])
    d = np.abs(x[:, None] - x[None])
    tree = linkage_tree(d)
    k, score = silhouette_cut(d, tree)
    assert k == 2 and 0.4 < score < 0.7
    assert silhouette_cut(d, tree, min_silhouette=0.7) == (1, 0.0)
    lab = choose_cut(d, tree, rule="silhouette", min_silhouette=0.7)
    assert len(set(lab.tolist())) == 1


def test_split_separated_merges_splits_clusters_the_graph_holds_apart() -> None:
    from backend.learning.refinements import split_separated_merges

    rng = np.random.default_rng(3)
    # Four groups of 10: A and B are each other's neighbours only (no shared affinity),
    # C's two halves share almost as much affinity across as within (one skill), D is far.
    group = np.repeat([0, 1, 2, 2, 3], [10, 10, 5, 5, 10])
    half = np.repeat([0, 1, 2, 3, 4], [10, 10, 5, 5, 10])
    aff = np.where(group[:, None] == group[None], 1.0, 0.0)
    aff[np.ix_(half == 2, half == 3)] = aff[np.ix_(half == 3, half == 2)] = 0.8
    aff = np.clip(aff + rng.uniform(0, 0.02, aff.shape), 0, 1)
    aff = 0.5 * (aff + aff.T)
    graph = 1.0 - aff
    np.fill_diagonal(graph, 0.0)
    # The tree D_B would give: A and B merge first of the groups (they look alike there).
    db = graph.copy()
    ab = np.isin(group, (0, 1))
    db[np.ix_(ab, ab)] = np.minimum(db[np.ix_(ab, ab)], 0.3)
    np.fill_diagonal(db, 0.0)
    tree = linkage_tree(db)
    assert len(set(labels_at(tree, 40, n_clusters=3).tolist())) == 3  # A+B, C, D
    k = split_separated_merges(tree, [aff], 3, max_ratio=0.15)
    assert k == 4  # A | B split; C's halves are not
    assert adjusted_rand_score(group, labels_at(tree, 40, n_clusters=k)) == 1.0
    assert split_separated_merges(tree, [aff], 3, max_ratio=0.0) == 3  # off
    # Words shared by A and B hide their one cue in the whole graph; the gesture's own graph
    # still holds them apart, and a merge is undone when either view holds it apart.
    worded = aff.copy()
    worded[np.ix_(group == 0, group == 1)] = worded[np.ix_(group == 1, group == 0)] = 0.5
    assert split_separated_merges(tree, [worded], 3, max_ratio=0.15) == 3
    assert split_separated_merges(tree, [worded, aff], 3, max_ratio=0.15) == 4


def test_multiscale_snn_and_split_by_opening() -> None:
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.normal(c, 0.05, size=(12, 2)) for c in ((0, 0), (3, 0), (0, 3))])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    ms = skill_graph_distances(d, n_neighbors="multiscale")
    assert np.allclose(ms, ms.T) and ms.min() >= 0 and ms.max() <= 1
    truth = np.repeat([0, 1, 2], 12)
    # The default judges the cut on both geometries; the graph alone shatters blobs larger
    # than sqrt(n) (it splits one of these three).
    lab = choose_cut(ms, linkage_tree(ms), rule="silhouette", score_distances=[d, ms])
    assert adjusted_rand_score(truth, lab) == 1.0
    big = np.concatenate(
        [rng.normal(c, 0.3, size=(36, 2)) for c in ((0, 0), (4, 0), (0, 4), (4, 4))]
    )
    db = np.linalg.norm(big[:, None] - big[None], axis=2)
    msb = skill_graph_distances(db, n_neighbors="multiscale")
    lab = choose_cut(msb, linkage_tree(msb), rule="silhouette", score_distances=[db, msb])
    assert adjusted_rand_score(np.repeat([0, 1, 2, 3], 36), lab) == 1.0
    # One cluster holding an S^D (opens its trial) and a prompt (never does), both tight:
    # split where the dendrogram and the opening flags agree; a cluster whose halves open
    # trials alike is left whole.
    x = np.concatenate([rng.normal(0, 0.05, 10), rng.normal(1, 0.05, 10)])
    dd = np.abs(x[:, None] - x[None])
    one = np.zeros(20, dtype=np.int64)
    opens = np.repeat([True, False], 10)
    assert adjusted_rand_score(opens, split_by_opening(dd, one, opens)) == 1.0
    mixed = np.tile([True, False], 10)
    assert len(set(split_by_opening(dd, one, mixed).tolist())) == 1


def test_two_stage_clustering_recovers_planted_skills_and_behaviors() -> None:
    # 3 skills x 6 trials; each trial: its skill's S^D (repeated once in half the trials) + a
    # praise shared by every skill. Distances: same behavior ~0.1, different ~1.
    rng = np.random.default_rng(1)
    kinds, trial_of = [], []
    for k in range(18):
        s = k % 3
        acts = [f"sd{s}"] + ([f"sd{s}"] if k % 2 else []) + ["praise"]
        kinds += acts
        trial_of += [k] * len(acts)
    kinds_arr = np.array(kinds)
    same = kinds_arr[:, None] == kinds_arr[None, :]
    d = np.where(same, 0.1, 1.0) + rng.uniform(0, 0.05, size=same.shape)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    clus = TwoStageClustering(
        opening_weight=3.0, skill_graph="none", shared_behaviors=True, set_distance="chamfer"
    )
    clus.fit(d, trial_of)
    skill_truth = [k % 3 for k in range(18)]
    assert adjusted_rand_score(skill_truth, clus.trial_skill_) == 1.0
    labels = [f"{skill_truth[t]}/{kind}" for t, kind in zip(trial_of, kinds, strict=True)]
    assert adjusted_rand_score(labels, clus.behavior_of_action_) == 1.0
    # Without the S^D weighting, the shared praise pulls skills together in plain D_B.
    plain = TwoStageClustering(skill_cut="otsu", set_distance="hungarian").fit(d, trial_of)
    assert plain.skill_distances_.shape == (18, 18)
    # Skills decided elsewhere (a count's joining): stage 3 runs on them as given.
    given = np.array([min(s, 1) for s in skill_truth])  # skills 1 and 2 as one
    refit = TwoStageClustering(
        opening_weight=3.0, skill_graph="none", shared_behaviors=True, set_distance="chamfer"
    ).fit(d, trial_of, trial_skills=given)
    assert adjusted_rand_score(given, refit.trial_skill_) == 1.0
    assert len(set(refit.skill_of_action_.tolist())) == 2
    with pytest.raises(ValueError, match="trial_skills holds 17 entries, one per trial"):
        TwoStageClustering().fit(d, trial_of, trial_skills=given[:17])


def _msr_scores(
    joints: list, labels: list[str], *, mirror_one_arm: bool = True
) -> tuple[float, float]:
    """1-NN label agreement and ARI at 13 clusters (SNN + average) of D_a's gesture part."""
    metric = ActionDistance(weighting="constant", mirror_one_arm=mirror_one_arm)
    d = metric.fit([(j, None) for j in joints]).pairwise([(j, None) for j in joints])
    nearest = np.where(np.eye(len(d), dtype=bool), np.inf, d).argmin(axis=1)
    snn = shared_neighbor_distances(d)
    lab13 = choose_cut(snn, linkage_tree(snn), rule="n_clusters", n_clusters=13)
    nn = float(np.mean([labels[i] == labels[j] for i, j in enumerate(nearest)]))
    return nn, adjusted_rand_score(labels, lab13)


def test_gesture_distance_clusters_real_msr_gestures(msr_gestures) -> None:
    joints = [g["frames"] for g in msr_gestures]
    nn_agreement, ari13 = _msr_scores(joints, [g["label"] for g in msr_gestures])
    print(f"MSR: 1-NN label agreement {nn_agreement:.3f}, ARI at 13 clusters {ari13:.3f}")
    assert nn_agreement >= 0.95  # measured 0.964
    assert ari13 >= 0.50  # measured 0.590


def test_real_msr_gestures_cluster_whichever_arm_made_them(msr_gestures) -> None:
    """The recordings' one-arm gestures are right-handed; half of them mirrored (made by
    left-handed people) must cluster nearly as well, where the literal D_a falls apart."""
    rng = np.random.default_rng(0)
    joints = [
        mirror_arms(np.asarray(g["frames"])) if rng.random() < 0.5 else np.asarray(g["frames"])
        for g in msr_gestures
    ]
    labels = [g["label"] for g in msr_gestures]
    scores = {m: _msr_scores(joints, labels, mirror_one_arm=m) for m in (True, False)}
    print(
        f"MSR, half mirrored: 1-NN, ARI at 13 with mirroring {scores[True]}, without {scores[False]}"
    )
    assert scores[True][0] >= 0.95  # measured 0.959
    assert scores[True][1] >= 0.50  # measured 0.554
    assert scores[False][1] < 0.40  # measured 0.325: which arm would otherwise decide


@pytest.fixture(scope="module")
def small_dataset() -> list:
    from backend.simulation import simulate_dataset

    return simulate_dataset(n_participants=2, n_sessions=2, random_state=3)


def assert_refits(res, preset: str) -> None:
    """What clustering was given is kept, so it can be re-fitted without D_a
    (clustering_sweep.py): the refit gives the stored behaviors."""
    m = res.model
    assert res.distance_parts is not None and res.trial_of_action is not None
    if m.params["learning"]["combine"] == "sum":
        assert np.allclose(res.distance_parts[0] + res.distance_parts[1], res.distances)
    assert len(res.trial_of_action) == len(m.actions) == len(res.rewards or [])
    assert len(res.prompted or []) == len(m.actions)
    refit = LearningParams(preset=preset).clustering()
    refit.fit(
        res.distances,
        res.trial_of_action,
        modality_terms=res.distance_parts,
        phrases=[a.phrase for a in m.actions],
        rewards=res.rewards,
        prompted=res.prompted,
        wizards=res.wizards,
        skill_partitions=res.skill_partitions,
    )
    refit_behaviors = np.where(refit.behavior_of_action_ >= 0, refit.behavior_of_action_, PRUNED)
    assert np.array_equal(refit_behaviors, m.behavior_of_action)


def test_learn_default_and_paper_presets_on_simulated_sessions(small_dataset, embedder) -> None:
    trials = [t for d in small_dataset for t in trial_recordings(d)]
    # Each trial knows its wizard (join_wizard_halves reads it).
    assert [t.wizard for t in trials] == [
        d.session.wizard for d in small_dataset for _ in trial_recordings(d)
    ] and all(t.wizard for t in trials)
    seen: list[tuple[str, float]] = []
    out = {}
    for preset in ("paper", "default"):
        res = learn_behavior_model(
            trials,
            params=LearningParams(preset=preset),
            embedder=embedder,
            progress=lambda s, f: seen.append((s, f)),
        )
        m = res.model
        assert len(m.actions) > len(trials)
        assert set(res.timing_s) >= {"embed", "distances", "clustering", "total"}
        assert np.isfinite(res.distances).all()
        assert_refits(res, preset)
        # The default also finds the skills on D_a's two variants; the paper's method does not.
        assert len(res.skill_partitions or []) == (2 if preset == "default" else 0)
        for labels in res.skill_partitions or []:
            assert labels.shape == (len(trials),)
        assert m.params["skill_partition"] in (
            ("D_a", "either", "active") if res.skill_partitions else ("D_a",)
        )
        assert json.loads(json.dumps(m.params))["learning"]["preset"] == preset
        assert m.params["sessions"] == sorted({t.session_id for t in trials})
        assert set(m.trial_skill) == {t.key for t in trials}
        for b, s in m.skill_of_behavior.items():
            assert set(m.skill_of_action[m.behavior_of_action == b].tolist()) == {s}
        out[preset] = score_clustering(small_dataset, m)
    assert ("clustering", 1.0) in seen and ("segment", 1.0) in seen
    d, p = out["default"], out["paper"]
    print(
        {
            k: (
                round(d[k].get("accuracy", d[k].get("f1")), 3),
                round(p[k].get("accuracy", p[k].get("f1")), 3),
            )
            for k in d
        }
    )
    # Floors a little under what was measured on this 36-trial set (see the report).
    assert d["segmentation"]["f1"] >= 0.95
    assert d["skills"]["accuracy"] >= 0.65
    assert d["behaviors"]["accuracy"] >= 0.55
    assert d["segmentation"]["f1"] > p["segmentation"]["f1"] + 0.2
    assert d["skills"]["accuracy"] > p["skills"]["accuracy"] + 0.1
    assert d["behaviors"]["accuracy"] > p["behaviors"]["accuracy"] + 0.1


def test_params_round_trip_and_override() -> None:
    p = LearningParams(preset="paper", gesture_weight=2.0)
    assert p.weighting == PRESETS["paper"]["weighting"] and p.gesture_weight == 2.0
    again = LearningParams.from_dict(json.loads(json.dumps(p.to_dict())))
    assert again == p
    with pytest.raises(ValueError):
        LearningParams(preset="nope")
    with pytest.raises(ValueError):
        LearningParams.from_dict({"preset": "default", "cut": 3})
    # A known number of target skills is the skill cut, unless a cut rule is named.
    assert LearningParams(n_skills=5).skill_cut == "n_clusters"
    assert LearningParams(n_skills=5, skill_cut="otsu").skill_cut == "otsu"
    assert LearningParams().skill_cut == PRESETS["default"]["skill_cut"]
    with pytest.raises(ValueError, match="n_skills"):
        LearningParams(n_skills=0)
    # A value of the wrong kind is refused by name: "False" would otherwise switch it on.
    with pytest.raises(ValueError, match="settle_trials must be true or false, got 'False'"):
        LearningParams.from_dict({"settle_trials": "False"})
    with pytest.raises(ValueError, match="n_skills must be an integer, got '12'"):
        LearningParams(n_skills="12")
    with pytest.raises(ValueError, match="skill_threshold must be a number"):
        LearningParams(skill_threshold="0.5")
    # Numbers of any kind where a number fits; a word where the knob takes one.
    assert LearningParams(skill_threshold=1, n_skills=np.int64(12)).n_skills == 12
    assert LearningParams(skill_neighbors="multiscale").skill_neighbors == "multiscale"
    # A word the knob does not take, or a rule without its number, is refused when the
    # parameters are given (a REST request, a CLI flag), not minutes into learning.
    for bad, match in (
        ({"skill_cut": "silhouete"}, "skill_cut must be one of 'otsu', 'silhouette'"),
        ({"linkage": "avg"}, "linkage must be one of"),
        ({"weighting": "unitfree"}, "weighting must be one of"),
        ({"phrase_join": "join"}, "phrase_join must be one of"),
        ({"skill_cut": "threshold"}, "skill_cut='threshold' needs skill_threshold"),
        ({"action_cut": "threshold"}, "action_cut='threshold' needs action_threshold"),
        ({"skill_neighbors": "many"}, "skill_neighbors must be a positive integer"),
        ({"skill_neighbors": 0}, "skill_neighbors must be a positive integer"),
    ):
        with pytest.raises(ValueError, match=match):
            LearningParams.from_dict(bad)
    assert LearningParams(skill_cut="threshold", skill_threshold=0.4).skill_threshold == 0.4
    # Numbers out of their range fail here too, by name (a negative weight would fail deep in
    # the clustering, a negative polynomial order in the smoothing).
    for bad, match in (
        ({"gesture_weight": -1.0}, r"gesture_weight must be at least 0, got -1.0"),
        ({"smooth_polyorder": -1}, r"smooth_polyorder must be at least 0"),
        ({"min_skill_trials": 0}, r"min_skill_trials must be at least 1"),
        ({"min_skill_share": 2.0}, r"min_skill_share must be in \[0, 1\], got 2.0"),
        ({"skill_split_ratio": float("nan")}, r"skill_split_ratio must be in \[0, 1\]"),
    ):
        with pytest.raises(ValueError, match=match):
            LearningParams.from_dict(bad)


def test_a_known_number_of_skills_is_kept(small_dataset, embedder) -> None:
    trials = [t for d in small_dataset for t in trial_recordings(d)]
    found = learn_behavior_model(trials, embedder=embedder)
    n_found = len(found.model.skills())
    assert n_found == 12  # measured: the data alone finds the 12 taught
    # Fewer given than found: the smallest found give their trials to the nearest others.
    res = learn_behavior_model(trials, params=LearningParams(n_skills=10), embedder=embedder)
    assert len(res.model.skills()) == 10 and res.model.params["skill_count"] == "joined"
    assert (
        "the data alone found 12 skills, not the 10 given: the smallest 2 gave their trials "
        "to the nearest skills" in res.warnings
    )
    # The ten largest found are kept whole (the two smallest' trials joined them).
    kept = [
        {k for k, s in res.model.trial_skill.items() if s == skill} for skill in res.model.skills()
    ]
    found_skills = sorted(
        (
            {k for k, s in found.model.trial_skill.items() if s == skill}
            for skill in found.model.skills()
        ),
        key=len,
    )
    assert all(any(f <= k for k in kept) for f in found_skills[2:])
    assert sum(len(k) for k in kept) == sum(len(f) for f in found_skills)
    # More given than found: the count is the cut, of D_a and of each of its variants, and
    # they vote as on the data's own cut.
    more = learn_behavior_model(trials, params=LearningParams(n_skills=13), embedder=embedder)
    assert len(more.model.skills()) == 13 and more.model.params["skill_count"] == "cut"
    assert len(more.skill_partitions) == 2
    assert all(len(set(p.tolist()) - {-1}) == 13 for p in more.skill_partitions)
    assert (
        "the data alone found 12 skills, not the 13 given: the count was the cut" in more.warnings
    )


def test_the_smallest_clusters_join_their_nearest_down_to_a_count() -> None:
    from backend.learning.refinements import absorb_smallest_clusters

    # Four skills: A, B, and two alike (C, D: 1.5 apart); a fragment of A split off 2.5 away.
    d, found = _point_clusters(
        [(0, 0), (6, 0), (12, 0), (13.5, 0), (0, 2.5)],
        [12, 12, 12, 12, 3],
        sd=0.2,
        rng=np.random.default_rng(1),
    )
    found[5] = -1  # a trial the data left alone (pruned) counts as a cluster of one
    out = absorb_smallest_clusters(found, d, n_clusters=4)
    assert len(np.unique(out)) == 4
    assert (out[-3:] == out[0]).all() and out[5] == out[0]  # the fragment rejoined A
    assert len(np.unique(out[24:36])) == 1 and out[24] != out[36]  # C and D stay apart
    # Cutting the tree at the count instead merges C and D, the fragment left as a skill.
    tree = linkage_tree(d)
    cut = labels_at(tree, len(d), n_clusters=4)
    assert cut[24] == cut[36] and cut[-1] != cut[0]


def test_a_given_count_survives_joining_wizards_halves(embedder) -> None:
    from backend.simulation import SimulationConfig, simulate_dataset

    # Two wizards: joining a skill's two wizard halves used to leave 11 skills of the 12
    # asked for (accuracy 0.872); the cut is now made finer until the joined count is met.
    demos = simulate_dataset(
        n_participants=4, n_sessions=2, random_state=2, config=SimulationConfig(n_wizards=2)
    )
    trials = [t for d in demos for t in trial_recordings(d)]
    res = learn_behavior_model(trials, params=LearningParams(n_skills=12), embedder=embedder)
    skills = score_clustering(demos, res.model)["skills"]
    assert skills["clusters"] == 12
    assert skills["accuracy"] >= 0.88  # measured 0.900
    # The data alone found 11 here, so the count was the cut, and learning says so.
    assert res.model.params["skill_count"] == "cut"
    assert "the data alone found 11 skills, not the 12 given: the count was the cut" in res.warnings


def test_a_trial_whose_sd_was_not_recorded_is_named_in_a_warning(embedder) -> None:
    from backend.learning.metrics import true_action_labels
    from backend.simulation import simulate_dataset

    # Seed 2: the recogniser dropped two S^Ds that had no gesture, so those two trials hold
    # only their praise, and nothing robot-side says which skill they taught.
    demos = simulate_dataset(random_state=2)
    res = learn_behavior_model([t for d in demos for t in trial_recordings(d)], embedder=embedder)
    labels = true_action_labels(demos, res.model)
    with_sd = {
        a.trial_key
        for a, label in zip(res.model.actions, labels, strict=True)
        if label and label.endswith("/sd")
    }
    without = {k for k in res.model.trial_skill if k not in with_sd}
    assert len(without) == 2
    warned = {w.split(":")[0] for w in res.warnings if "holds only consequences" in w}
    assert warned == {f"trial {s}#{i}" for s, i in without}
    assert "trial S-P01-3#0: it holds only consequences ('awesome'), no S^D or prompt" in "".join(
        res.warnings
    )


def test_a_praise_only_trial_moves_to_the_skill_its_spoken_answer_names() -> None:
    from backend.learning.refinements import place_by_spoken_answer

    # Skills 0 ("a pilot") and 1 ("the cow"), three answers each; trial 6 holds only praise
    # and sits in skill 0, but its child said "cow": the three nearest answers are skill 1's.
    pilot, cow, hi = np.eye(3)
    answers = [pilot, pilot, pilot, cow, cow, cow, cow, None, hi]
    skills = np.array([0, 0, 0, 1, 1, 1, 0, 1, 0])
    unplaced = np.zeros(9, dtype=bool)
    unplaced[[6, 7]] = True
    out = place_by_spoken_answer(skills, answers, unplaced)
    assert out.tolist() == [0, 0, 0, 1, 1, 1, 1, 1, 0]  # trial 7 was silent: it stays
    # Neighbours that disagree leave the trial where it was.
    split = [pilot, pilot, cow, cow, cow, pilot, 0.6 * pilot + 0.8 * cow, None, None]
    mixed = np.array([0, 0, 0, 1, 1, 1, 0, 1, 1])
    assert place_by_spoken_answer(mixed, split, unplaced)[6] == 0
    # A trial alone in its skill keeps it: a given count stays whole.
    alone = skills.copy()
    alone[6] = 2
    assert place_by_spoken_answer(alone, answers, unplaced)[6] == 2


def test_a_praise_only_trial_with_a_spoken_answer_is_placed_by_it(embedder) -> None:
    from backend.learning.metrics import true_action_labels
    from backend.simulation import SimulationConfig, simulate_dataset

    # Seed 350 with a recogniser that misses one utterance in twenty: a wh-question's S^D
    # is lost, and the trial holds only its praise. The child's answer ("a pilot") names
    # the skill the praise rewarded.
    demos = simulate_dataset(random_state=350, config=SimulationConfig(stt_drop_rate=0.05))
    trials = [t for d in demos for t in trial_recordings(d)]
    res = learn_behavior_model(trials, embedder=embedder)
    placed = [w for w in res.warnings if "placed by the participant's answer" in w]
    assert placed == [
        "trial S-P01-4#2: it holds only consequences ('yes that's right'), no S^D or prompt: "
        "its skill was placed by the participant's answer before them ('a pilot'), check it"
    ]
    labels = true_action_labels(demos, res.model)
    skill = res.model.trial_skill[("S-P01-4", 2)]
    others = [
        label.split("/")[0]
        for a, label in zip(res.model.actions, labels, strict=True)
        if label and a.trial_key != ("S-P01-4", 2) and res.model.trial_skill[a.trial_key] == skill
    ]
    assert max(set(others), key=others.count) == "wh_plane"
    i = next(i for i, a in enumerate(res.model.actions) if a.trial_key == ("S-P01-4", 2))
    assert int(res.model.skill_of_action[i]) == skill  # its praise moved with it


def test_a_given_count_the_data_agrees_with_keeps_the_skills_found(embedder) -> None:
    from backend.simulation import SimulationConfig, simulate_dataset

    demos = simulate_dataset(
        n_participants=4, n_sessions=2, random_state=0, config=SimulationConfig(n_wizards=2)
    )
    trials = [t for d in demos for t in trial_recordings(d)]
    found = learn_behavior_model(trials, embedder=embedder).model
    given = learn_behavior_model(trials, params=LearningParams(n_skills=12), embedder=embedder)
    assert len(found.skills()) == 12 and found.params["skill_count"] is None
    # The skills found from the data (D_a's variants voting) have the count: they are kept.
    assert given.model.params["skill_count"] == "found"
    assert given.model.trial_skill == found.trial_skill
    assert not any("the data alone found" in w for w in given.warnings)
    assert given.model.params["learning"]["n_skills"] == 12


def test_an_sd_and_its_prompt_said_back_to_back_stay_two_actions(embedder) -> None:
    # Four trials say the S^D and the prompt apart; one says them 0.2 s apart (as error
    # correction does); one has the S^D split by the recogniser (0.1 s pause).
    apart = [
        (1.0, 2.0, "who flies a plane"),
        (5.0, 6.2, "a pilot flies a plane"),
        (9.0, 9.6, "great job"),
    ]
    back_to_back = [
        (1.0, 2.0, "who flies a plane"),
        (2.2, 3.4, "a pilot flies a plane"),
        (9.0, 9.6, "great job"),
    ]
    split = [(1.0, 1.8, "who flies"), (1.9, 2.6, "a plane"), (5.0, 6.2, "a pilot flies a plane")]
    trials = [
        make_trial(duration_s=11.0, phrases=phrases, trial_index=i, seed=i)
        for i, phrases in enumerate([apart] * 4 + [back_to_back, split])
    ]

    def phrases_of(params: LearningParams) -> list[list[str | None]]:
        model = learn_behavior_model(trials, params=params, embedder=embedder).model
        return [[a.phrase for a in model.actions if a.trial_index == i] for i in (4, 5)]

    assert phrases_of(LearningParams()) == [
        ["who flies a plane", "a pilot flies a plane", "great job"],
        ["who flies a plane", "a pilot flies a plane"],
    ]
    # The gap rule alone joins the S^D and its prompt into one action.
    assert phrases_of(LearningParams(phrase_join="gap"))[0] == [
        "who flies a plane a pilot flies a plane",
        "great job",
    ]

    # A prompt worded as never said alone looks like half of its S^D to typicality; the
    # wizard's prompt button, pressed just before it, keeps it an action of its own.
    rare = make_trial(
        duration_s=11.0,
        phrases=[(1.0, 2.0, "who flies a plane"), (2.2, 2.9, "say pilot"), (9.0, 9.6, "great job")],
        trial_index=6,
        seed=6,
    )
    press = Event(t=2.1, type="prompt_level", value=2, has_value=True)
    for events, want in (
        ((), ["who flies a plane say pilot", "great job"]),
        ((press,), ["who flies a plane", "say pilot", "great job"]),
    ):
        with_rare = [*trials, dataclasses.replace(rare, events=events)]
        model = learn_behavior_model(with_rare, embedder=embedder).model
        assert [a.phrase for a in model.actions if a.trial_index == 6] == want


def test_bad_input_completes_with_warnings_and_no_nan(embedder) -> None:
    ok = [
        make_trial(
            duration_s=10.0,
            gestures=[(2.0, bump(40, amplitude_m=0.3))],
            phrases=[(2.1, 3.0, "do this"), (6.0, 7.0, "good job")],
            trial_index=k,
            seed=k,
        )
        for k in range(4)
    ]
    quiet = make_trial(duration_s=8.0, trial_index=4, seed=9)
    one = make_trial(duration_s=8.0, phrases=[(1.0, 2.0, "good job")], trial_index=5, seed=10)
    lost = make_trial(
        duration_s=8.0, phrases=[(1.0, 2.0, "who flies a plane"), (4.0, 4.5, " ")], trial_index=6
    )
    lost = TrialRecording(
        **{**lost.__dict__, "robot_joints": np.full_like(lost.robot_joints, np.nan)}
    )
    trials = [*ok, quiet, one, lost]
    for preset in ("default", "paper"):
        res = learn_behavior_model(trials, params=LearningParams(preset=preset), embedder=embedder)
        text = "\n".join(res.warnings)
        assert "S-test#4: no robot activity" in text
        assert "S-test#5: only one action" in text
        assert "S-test#6: robot joints lost for the whole trial" in text
        assert "S-test#6: empty robot phrase" in text
        m = res.model
        assert m.trial_skill[("S-test", 4)] == PRUNED
        assert np.isfinite(res.distances).all()
        assert_refits(res, preset)
        assert all(np.isfinite(a.joints).all() for a in m.actions)
        assert "NaN" not in json.dumps(m.params)
    empty = learn_behavior_model([quiet], embedder=embedder)
    assert empty.model.actions == [] and empty.model.trial_skill == {("S-test", 4): PRUNED}


def test_action_neighbors_keep_a_skill_done_in_two_styles_together() -> None:
    # Two skills, each gesture done in three styles that lie farther apart (0.9) than the two
    # skills' gestures do (0.6): mean distances pair trials by style, not skill. Each trial
    # holds an S^D and a prompt of its skill in independently drawn styles, and every action's
    # nearest neighbours are of its own style, so the neighbour graph links a skill's styles.
    rng = np.random.default_rng(4)
    style_of, trial_of = [], []
    for k in range(24):
        skill = k % 2
        for _ in range(2):
            style_of.append((skill, int(rng.integers(3))))
            trial_of.append(k)
    st = np.array(style_of)
    same_skill = st[:, 0][:, None] == st[:, 0][None, :]
    same_style = same_skill & (st[:, 1][:, None] == st[:, 1][None, :])
    d = np.where(same_style, 0.1, np.where(same_skill, 0.9, 0.6))
    d = d + rng.uniform(0, 0.05, size=d.shape)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    trial_of_arr = np.array(trial_of)
    truth = np.arange(24) % 2
    knn = action_neighbor_trial_distances(d, trial_of_arr)
    assert knn.shape == (24, 24) and np.allclose(knn, knn.T) and np.all(np.diag(knn) == 0)
    by_neighbors = labels_at(linkage_tree(knn), 24, n_clusters=2)
    assert adjusted_rand_score(truth, by_neighbors) == 1.0
    # The mean action distance between trials (D_b of one-behavior trials) gets it wrong.
    members = [np.flatnonzero(trial_of_arr == k) for k in range(24)]
    mean_d = np.array([[d[np.ix_(a, b)].mean() for b in members] for a in members])
    by_mean = labels_at(linkage_tree(mean_d), 24, n_clusters=2)
    assert adjusted_rand_score(truth, by_mean) < 0.5


def test_reweigh_by_opening_lets_the_words_separate_an_imitation_sd_from_its_prompt() -> None:
    # An imitation skill: S^D ("do this") and prompt ("like this") carry the same gesture in
    # two styles (gesture part: style noise, 0 or 0.8); the words tell them apart (0.3).
    rng = np.random.default_rng(5)
    opens = np.repeat([True, False], 10)
    style = rng.integers(2, size=20)
    gesture = np.where(style[:, None] == style[None, :], 0.0, 0.8)
    verbal = np.where(opens[:, None] == opens[None, :], 0.0, 0.3)
    for m in (gesture, verbal):
        np.fill_diagonal(m, 0.0)
    mixed, w = reweigh_by_opening(gesture, verbal, opens)
    assert w == min(GESTURE_WEIGHTS)
    lab = labels_at(linkage_tree(mixed), 20, n_clusters=2)
    assert adjusted_rand_score(opens, lab) == 1.0
    assert (
        adjusted_rand_score(opens, labels_at(linkage_tree(gesture + verbal), 20, n_clusters=2)) < 1
    )
    # Without two opening and two other actions there is nothing to judge by: D_a as is.
    same, w1 = reweigh_by_opening(gesture[:3, :3], verbal[:3, :3], np.array([True, False, False]))
    assert w1 == 1.0 and np.allclose(same, gesture[:3, :3] + verbal[:3, :3])


def test_worded_like_marks_a_wording_that_opens_some_trial_of_the_same_skill() -> None:
    phrases = ["Who says moo?", "the cow says moo", "who  says moo", None, "who says moo", "cow"]
    opens = np.array([True, False, False, True, False, False])
    skills = np.array([0, 0, 0, 0, 1, -1])
    out = worded_like(phrases, opens, skills)
    # Case, punctuation and spacing aside; silent actions only by their own mark; never across
    # skills.
    assert out.tolist() == [True, False, True, True, False, False]
    # A share: "cow" ends one of its two uses, "good job" both.
    ends = np.array([False, True, True, True, True])
    phrases = ["cow", "cow", "good job", "good job", "yay"]
    majority = worded_like(phrases, ends, np.zeros(5, dtype=np.int64), share=0.5)
    assert majority.tolist() == [True, True, True, True, True]
    # A worded action is judged by its wording: the "cow" that ended a trial (given up after
    # that prompt) is not a consequence when most uses of "cow" do not end one.
    strict = worded_like(phrases, ends, np.zeros(5, dtype=np.int64), share=0.75)
    assert strict.tolist() == [False, False, True, True, True]


def test_worded_like_asks_sibling_skills_about_a_wording_its_own_skill_never_opened_with() -> None:
    phrases = [
        "how do i feel",  # opens trials of skills 0 and 1
        "how do i feel",
        "how do i feel",  # skill 2 used it only to re-deliver its S^D
        "say angry",  # skill 2's prompt: never opens a trial anywhere
        "say sad",  # skill 0's prompt, also said once by skill 1 where it opened a trial
        "say sad",
        "say sad",
        "say sad",
    ]
    opens = np.array([True, True, False, False, False, False, False, True])
    skills = np.array([0, 1, 2, 2, 0, 0, 0, 1])
    own = worded_like(phrases, opens, skills)
    assert own.tolist() == [True, True, False, False, False, False, False, True]
    shared = worded_like(phrases, opens, skills, other_skills_share=0.5)
    # "say sad" opened one of its four uses: below half, still a prompt in skill 0.
    assert shared.tolist() == [True, True, True, False, False, False, False, True]


def test_worded_like_reads_a_once_heard_wording_as_the_often_heard_one_it_misspells() -> None:
    from backend.learning.refinements import RESPELL_SIMILARITY

    phrases = [
        "what am i feeling",  # the S^D, opening two trials
        "what am i feeling",
        "what the am feeling",  # heard once, mid-trial: a recognition error of the S^D
        "i am sad",  # a prompt, heard twice
        "i am sad",
        "i am sat",  # heard once: the prompt misheard
        "can you show me how i feel",  # heard once, like no other wording: left as it is
    ]
    opens = np.array([True, True, False, False, False, False, False])
    skills = np.zeros(len(phrases), dtype=np.int64)
    plain = worded_like(phrases, opens, skills)
    assert plain.tolist() == [True, True, False, False, False, False, False]
    respelled = worded_like(phrases, opens, skills, respell=RESPELL_SIMILARITY)
    assert respelled.tolist() == [True, True, True, False, False, False, False]
    # A once-heard wording that opens a trial keeps its own mark; other skills' wordings
    # are no model.
    other = worded_like(
        phrases, opens, np.r_[np.ones(2), np.zeros(5)].astype(np.int64), respell=0.8
    )
    assert not other[2]  # its skill's often-heard wordings are prompts


def test_wording_roles_keep_an_error_correction_sd_apart_from_a_prompt_worded_alike() -> None:
    # One skill, 8 trials: S^D ("who says moo"), in half of them an error correction (the S^D
    # again, mid-trial) and a prompt ("the cow says moo"), then praise. D_a cannot tell the
    # S^D from the prompt (0.1 apart, as close as two S^Ds); only where each wording comes can.
    rng = np.random.default_rng(3)
    kinds, trial_of, phrases = [], [], []
    words = {"sd": "who says moo", "prompt": "the cow says moo", "praise": "good job"}
    for k in range(8):
        acts = ["sd"] + (["sd", "prompt"] if k % 2 else ["prompt"]) + ["praise"]
        kinds += acts
        trial_of += [k] * len(acts)
        phrases += [words[a] for a in acts]
    kinds_arr = np.array(kinds)
    praise = kinds_arr == "praise"
    d = np.where(praise[:, None] == praise[None, :], 0.1, 1.0) + rng.uniform(
        0, 0.02, (len(kinds),) * 2
    )
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    common = dict(skill_cut="n_clusters", n_skills=1, min_skill_trials=1)
    with_roles = TwoStageClustering(**common, wording_roles=True).fit(d, trial_of, phrases=phrases)
    assert with_roles.opening_worded_.tolist() == (kinds_arr == "sd").tolist()
    assert adjusted_rand_score(kinds, with_roles.behavior_of_action_) == 1.0
    without = TwoStageClustering(**common).fit(d, trial_of, phrases=phrases)
    assert adjusted_rand_score(kinds, without.behavior_of_action_) < 1.0


def test_a_trial_of_one_action_does_not_make_its_wording_an_sd() -> None:
    # One skill, 8 trials of S^D, prompt, praise, and one "trial" holding only a praise (the
    # recogniser dropped its S^D): that praise opens its trial, yet "good job" stays a
    # consequence wherever it comes.
    rng = np.random.default_rng(4)
    words = {"sd": "who says moo", "prompt": "the cow says moo", "praise": "good job"}
    kinds = [a for _ in range(8) for a in ("sd", "prompt", "praise")] + ["praise"]
    trial_of = [k for k in range(8) for _ in range(3)] + [8]
    phrases = [words[a] for a in kinds]
    kinds_arr = np.array(kinds)
    code = np.unique(kinds_arr, return_inverse=True)[1]
    d = np.where(code[:, None] == code[None, :], 0.1, 1.0) + rng.uniform(0, 0.02, (len(kinds),) * 2)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    fitted = TwoStageClustering(
        skill_cut="n_clusters", n_skills=1, min_skill_trials=1, wording_roles=True
    ).fit(d, trial_of, phrases=phrases)
    assert fitted.opening_worded_.tolist() == (kinds_arr == "sd").tolist()
    assert fitted.closing_worded_[kinds_arr == "praise"].all()


def test_wording_roles_keep_a_reward_apart_from_a_prompt_worded_alike() -> None:
    # Manding, 8 trials: S^D, then in half the trials a prompt ("say i want the song"), then
    # the reward ("here is your song"), which ends the trial. Reward and prompt are as close
    # as two prompts; the reward's place (it ends its trials) tells them apart.
    rng = np.random.default_rng(4)
    words = {
        "sd": "what do you want",
        "prompt": "say i want the song",
        "reward": "here is your song",
    }
    kinds, trial_of = [], []
    for k in range(8):
        acts = ["sd"] + (["prompt"] if k % 2 else []) + ["reward"]
        kinds += acts
        trial_of += [k] * len(acts)
    kinds_arr = np.array(kinds)
    sd = kinds_arr == "sd"
    d = np.where(sd[:, None] == sd[None, :], 0.1, 1.0) + rng.uniform(0, 0.02, (len(kinds),) * 2)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    clus = TwoStageClustering(
        skill_cut="n_clusters", n_skills=1, min_skill_trials=1, wording_roles=True
    )
    clus.fit(d, trial_of, phrases=[words[k] for k in kinds])
    assert clus.closing_worded_.tolist() == (kinds_arr == "reward").tolist()
    assert adjusted_rand_score(kinds, clus.behavior_of_action_) == 1.0


def test_the_prompt_button_makes_an_action_a_prompt_whatever_its_words() -> None:
    # Wh-question, 8 trials: S^D "what says moo", in half of them the wizard presses the prompt
    # button and says the question again with the answer modelled (a prompt worded like the
    # S^D), then praise. By words alone the prompt is the S^D re-delivered.
    rng = np.random.default_rng(6)
    kinds, trial_of, phrases, pressed = [], [], [], []
    for k in range(8):
        acts = ["sd", "prompt", "praise"] if k % 2 else ["sd", "praise"]
        kinds += acts
        trial_of += [k] * len(acts)
        phrases += [
            {"sd": "what says moo", "prompt": "what says moo", "praise": "good job"}[a]
            for a in acts
        ]
        pressed += [a == "prompt" for a in acts]
    kind = np.array(kinds)
    d = np.where(kind[:, None] == kind[None, :], 0.1, 1.0) + rng.uniform(0, 0.02, (len(kind),) * 2)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)

    def fit(**kw: object) -> np.ndarray:
        clus = TwoStageClustering(
            skill_cut="n_clusters", n_skills=1, min_skill_trials=1, wording_roles=True
        )
        return clus.fit(d, trial_of, phrases=phrases, **kw).behavior_of_action_

    assert adjusted_rand_score(kinds, fit(prompted=pressed)) == 1.0
    blind = fit()
    assert len(set(blind[kind != "praise"].tolist())) == 1  # S^D and prompt: one behavior


def test_redelivered_openings_asks_the_nearest_labelled_action_of_the_skill() -> None:
    # Skill 0: S^Ds 0-1, pressed prompts 2-3, candidates 4 and 6 (near an S^D) and 5 (near a
    # prompt). Skill 1 (7-9) has one pressed prompt only: its candidate 9 is left alone.
    near = [(4, 0, 0.2), (4, 2, 0.5), (6, 1, 0.3), (5, 1, 0.6), (5, 3, 0.3), (9, 7, 0.1)]
    d = np.full((10, 10), 1.0)
    for a, b, v in near:
        d[a, b] = d[b, a] = v
    np.fill_diagonal(d, 0.0)
    skills = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1, 1])
    openings = np.isin(np.arange(10), [0, 1, 7])
    prompts = np.isin(np.arange(10), [2, 3, 8])
    candidates = np.isin(np.arange(10), [4, 5, 6, 9])
    kw = dict(openings=openings, prompts=prompts, candidates=candidates)
    assert np.flatnonzero(redelivered_openings(d, skills, **kw)).tolist() == [4, 6]
    # Where most candidates lie nearest a pressed prompt, the button does not mark the
    # prompts (pressed for some only): nothing is marked.
    d[6, 1] = d[1, 6] = d[6, 2] = d[2, 6] = 1.0
    d[6, 3] = d[3, 6] = 0.2
    assert not redelivered_openings(d, skills, **kw).any()


def test_an_unpressed_reworded_sd_mid_trial_joins_the_sd_where_prompts_are_pressed() -> None:
    # One skill, 8 trials: S^D "what says moo", a pressed prompt "say moo", praise; in half
    # of them an error correction first re-delivers the S^D in words heard only then. No
    # wording rule can place a once-heard wording; the pressed prompts and the S^Ds can.
    rng = np.random.default_rng(8)
    reworded = iter(["which animal says moo", "who goes moo", "tell me what says moo", "moo?"])
    words = {"sd": "what says moo", "prompt": "say moo", "praise": "good job"}
    kinds, trial_of, phrases, pressed, again = [], [], [], [], []
    for k in range(8):
        acts = ["sd"] + (["sd"] if k % 2 else []) + ["prompt", "praise"]
        for j, a in enumerate(acts):
            kinds.append(a)
            trial_of.append(k)
            again.append(a == "sd" and j > 0)
            phrases.append(next(reworded) if again[-1] else words[a])
            pressed.append(a == "prompt")
    kind = np.array(kinds)
    d = np.where(kind[:, None] == kind[None, :], 0.2, 1.0) + rng.uniform(0, 0.05, (len(kind),) * 2)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)

    def fit(**kw: object) -> TwoStageClustering:
        clus = TwoStageClustering(
            skill_cut="n_clusters", n_skills=1, min_skill_trials=1, wording_roles=True
        )
        return clus.fit(d, trial_of, phrases=phrases, **kw)

    pressed_fit = fit(prompted=pressed)
    assert pressed_fit.opening_worded_.tolist() == (kind == "sd").tolist()
    assert adjusted_rand_score(kinds, pressed_fit.behavior_of_action_) == 1.0
    # Without the button the re-deliveries are left with the prompts.
    assert not fit().opening_worded_[np.array(again)].any()


def test_the_reward_button_names_each_consequence_behavior() -> None:
    # Manding, 8 trials: S^D, then the reward the child asked for; D_a cannot tell "here is
    # your song" from "here is your video" (one word apart), the wizard's reward button can.
    from backend.learning.recordings import rewards_of_actions

    rng = np.random.default_rng(5)
    given = ["song", "video"] * 4
    kinds, trial_of, phrases, rewards = [], [], [], []
    for k, r in enumerate(given):
        kinds += ["sd", f"reward_{r}"]
        trial_of += [k, k]
        phrases += ["what do you want", f"here is your {r}"]
        rewards += [None, r]
    sd = np.array(kinds) == "sd"
    d = np.where(sd[:, None] == sd[None, :], 0.1, 1.0) + rng.uniform(0, 0.02, (len(kinds),) * 2)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    clus = TwoStageClustering(
        skill_cut="n_clusters", n_skills=1, min_skill_trials=1, wording_roles=True
    )
    clus.fit(d, trial_of, phrases=phrases, rewards=rewards)
    assert adjusted_rand_score(kinds, clus.behavior_of_action_) == 1.0
    # Without the button the two rewards are one behavior.
    blind = TwoStageClustering(
        skill_cut="n_clusters", n_skills=1, min_skill_trials=1, wording_roles=True
    )
    blind.fit(d, trial_of, phrases=phrases)
    assert len(set(blind.behavior_of_action_[~sd].tolist())) == 1

    # The button press goes to the action that starts just after it (or while it is pressed).
    trial = make_trial(duration_s=12.0, phrases=[(1.0, 2.0, "what do you want")])
    trial = dataclasses.replace(
        trial, events=(Event(t=6.9, type="reward", value="song", has_value=True),)
    )
    acts = [
        Action("S-test", 0, 1.0, 2.0, "what do you want", np.zeros((0, 12))),
        Action("S-test", 0, 4.0, 5.0, "say i want the song", np.zeros((0, 12))),
        Action("S-test", 0, 7.1, 8.5, "here is your song", np.zeros((0, 12))),
    ]
    assert rewards_of_actions(trial, acts) == [None, None, "song"]


def test_a_named_reward_is_never_folded_into_shared_praise() -> None:
    # Two skills of 6 trials: manding (S^D, then the game or the video the child asked for)
    # and another (S^D, praise). "here is your game" sits as near the other skill's praise
    # as its own skill's rewards, so its neighbours look shared; the reward button still
    # names it, and each reward stays a behavior of its own.
    rng = np.random.default_rng(3)
    kinds, trial_of, phrases, rewards = [], [], [], []
    for k in range(12):
        manding = k < 6
        r = ("game", "video")[k % 2]
        kinds += ["sd_m", f"reward_{r}"] if manding else ["sd_o", "praise"]
        trial_of += [k, k]
        phrases += (
            ["what do you want", f"here is your {r}"] if manding else ["what is this", "good job"]
        )
        rewards += [None, r if manding else None]
    kind = np.array(kinds)
    ending = ~np.char.startswith(kind, "sd")
    d = np.where(kind[:, None] == kind[None, :], 0.1, 1.0)
    d = np.where(ending[:, None] & ending[None, :], 0.15, d)
    d = d + rng.uniform(0, 0.02, d.shape)
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    clus = TwoStageClustering(
        skill_cut="n_clusters",
        n_skills=2,
        min_skill_trials=1,
        wording_roles=True,
        shared_behaviors=True,
    )
    clus.fit(d, trial_of, phrases=phrases, rewards=rewards)
    manding = np.arange(len(kind)) < 12
    assert adjusted_rand_score(kind[manding], clus.behavior_of_action_[manding]) == 1.0
    # Most rewards' neighbours do lie mostly in the other skill: by that rule alone those
    # would have been one shared behavior, game and video together.
    assert (clus.cross_skill_spread_[np.char.startswith(kind, "reward")] >= 0.5).sum() >= 4


def test_rare_silent_behaviors_are_pruned_as_incidental_motion() -> None:
    # Skill 0 has 6 trials (0-5), skill 1 has 3 (6-8). Behavior 2: silent, in 1 of 6
    # trials (a scratch): pruned. Behavior 3: silent, in 3 of 6 (a gesture-only prompt):
    # kept. Behavior 4: in 1 of 6 but spoken once: kept. Behavior 6: silent, in 1 of 3
    # trials of skill 1: at the share (1/3), kept.
    behavior = np.array([0, 0, 0, 0, 0, 0, 1, 2, 3, 3, 3, 4, 4, 5, 5, 5, 6])
    skill = np.array([0] * 13 + [1] * 4)
    trial = np.array([0, 1, 2, 3, 4, 5, 0, 2, 1, 3, 5, 4, 4, 6, 7, 8, 6])
    silent = np.zeros(len(behavior), dtype=bool)
    silent[[7, 8, 9, 10, 11, 16]] = True
    out = prune_incidental_behaviors(behavior, skill, trial, silent=silent, min_share=1 / 3)
    assert out[7] == -1
    # The others keep their order, renumbered without the gap.
    np.testing.assert_array_equal(out, [0, 0, 0, 0, 0, 0, 1, -1, 2, 2, 2, 3, 3, 4, 4, 4, 5])
    # Off: nothing changes; already-pruned actions stay pruned.
    same = prune_incidental_behaviors(behavior, skill, trial, silent=silent, min_share=0.0)
    np.testing.assert_array_equal(same, behavior)
    behavior[0] = -1
    assert (
        prune_incidental_behaviors(behavior, skill, trial, silent=silent, min_share=1 / 3)[0] == -1
    )


def test_the_default_prunes_the_wizards_stray_motion_and_no_true_action(embedder) -> None:
    """The simulated wizard scratches, touches their nose or rests a hand on a hip between
    actions (not actions). Measured when written on seed 0: 47 behaviors without the rule,
    40 with it (38 true), behavior accuracy 0.975 both."""
    from backend.simulation import simulate_dataset

    demos = simulate_dataset(random_state=0)
    trials = [t for d in demos for t in trial_recordings(d)]
    on = learn_behavior_model(trials, embedder=embedder)
    off = learn_behavior_model(
        trials, params=LearningParams(min_silent_behavior_share=0.0), embedder=embedder
    )
    a, b = score_clustering(demos, on.model), score_clustering(demos, off.model)
    assert a["behaviors"]["accuracy"] == b["behaviors"]["accuracy"]
    assert a["behaviors"]["clusters"] <= b["behaviors"]["clusters"] - 4
    pruned = np.flatnonzero(
        (on.model.behavior_of_action == PRUNED) & (off.model.behavior_of_action != PRUNED)
    )
    assert len(pruned) and all(on.model.actions[i].phrase is None for i in pruned)


def test_two_skills_split_by_two_wizards_are_joined_in_rounds() -> None:
    from backend.learning.refinements import join_wizard_halves

    # A1, B1 (W1) and A2, B2 (W2): A1 and A2 are mutual nearest; B2's nearest of W1's is A1,
    # taken in the first round; in the second B1 and B2 are each other's nearest.
    rng = np.random.default_rng(4)
    centres = [(30, 0), (0, 30), (30, 30), (0, 0), (-1.2, 1.5), (1, 0), (-1.2, 0)]
    sizes = [12, 12, 12, 6, 6, 6, 6]  # three shared skills, then A1, B1 (W1), A2, B2 (W2)
    d, labels = _point_clusters(centres, sizes, sd=0.05, rng=rng)
    wizards = np.array((["W1", "W2"] * 6) * 3 + ["W1"] * 12 + ["W2"] * 12)
    out = join_wizard_halves(labels, [d], wizards)
    assert len(set(out.tolist())) == 5
    assert out[labels == 3][0] == out[labels == 5][0]  # A1 + A2
    assert out[labels == 4][0] == out[labels == 6][0]  # B1 + B2


def test_joins_made_in_two_views_swap_partners_where_both_views_agree() -> None:
    from backend.learning.refinements import join_wizard_halves

    # A1, B1 (W1) and A2, B2 (W2), as in real motion: W1's wave (A1) is nearest W2's
    # touch-head (B2) in the first view, so they join; B1 and A2, left over, join in the
    # second. Both views put A1 + A2 and B1 + B2 nearer in sum: those are the joins.
    labels = np.repeat(np.arange(7), [12, 12, 12, 6, 6, 6, 6])
    wizards = np.array(["W1", "W2"] * 18 + ["W1"] * 12 + ["W2"] * 12)

    def items(between: np.ndarray) -> np.ndarray:
        d = between[np.ix_(labels, labels)].copy()
        d[labels[:, None] == labels[None, :]] = 0.1
        np.fill_diagonal(d, 0.0)
        return d

    def between(*, a1a2: float, a1b2: float, b1a2: float, b1b2: float) -> np.ndarray:
        m = np.full((7, 7), 10.0)  # S0, S1, S2 (both wizards'), A1, B1, A2, B2
        for (i, j), v in {(3, 5): a1a2, (3, 6): a1b2, (4, 5): b1a2, (4, 6): b1b2}.items():
            m[i, j] = m[j, i] = v
        m[3, 4] = m[4, 3] = m[5, 6] = m[6, 5] = 0.5  # a wizard's own two: never joined
        return m

    first = between(a1a2=1.1, a1b2=1.0, b1a2=1.6, b1b2=1.3)
    second = between(a1a2=0.9, a1b2=1.0, b1a2=1.0, b1b2=0.9)
    out = join_wizard_halves(labels, [items(first), items(second)], wizards)
    assert len(set(out.tolist())) == 5
    assert out[labels == 3][0] == out[labels == 5][0]  # A1 + A2
    assert out[labels == 4][0] == out[labels == 6][0]  # B1 + B2
    # Where the second view disagrees (B1 + A2 nearer there in sum), the first joins stand.
    second = between(a1a2=0.9, a1b2=1.0, b1a2=0.5, b1b2=0.9)
    out = join_wizard_halves(labels, [items(first), items(second)], wizards)
    assert out[labels == 3][0] == out[labels == 6][0]  # A1 + B2
    assert out[labels == 4][0] == out[labels == 5][0]  # B1 + A2


def test_a_skill_three_wizards_taught_apart_is_joined_in_two_rounds() -> None:
    from backend.learning.refinements import join_wizard_halves

    rng = np.random.default_rng(5)
    centres = [(30, 0), (0, 30), (30, 30), (0, 0), (1, 0), (2.5, 0)]
    sizes = [12, 12, 12, 6, 6, 6]  # three shared skills, then one skill's W1, W2, W3 parts
    d, labels = _point_clusters(centres, sizes, sd=0.05, rng=rng)
    wizards = np.array((["W1", "W2", "W3"] * 4) * 3 + ["W1"] * 6 + ["W2"] * 6 + ["W3"] * 6)
    out = join_wizard_halves(labels, [d], wizards)
    assert len(set(out.tolist())) == 4
    assert len(set(out[labels >= 3].tolist())) == 1
    # A cluster spread thin over many wizards belongs to all of them, not to none.
    many = wizards.copy()
    many[labels == 0] = np.array([f"W{i}" for i in range(1, 7)] * 2)
    assert (join_wizard_halves(labels, [d], many)[labels == 0] == out[labels == 0]).all()
    assert len(set(join_wizard_halves(labels, [d], many).tolist())) == 4
    # A part two wizards share is not joined with either wizard's own part.
    two = wizards.copy()
    two[labels == 5] = np.array(["W1", "W2"] * 3)
    joined = join_wizard_halves(labels, [d], two)
    assert joined[labels == 5][0] not in set(joined[labels < 5].tolist())


def test_one_session_of_distinct_skills_learned_as_one_skill_is_flagged(embedder) -> None:
    from backend.simulation import simulate_dataset

    # One session: nine trials, each a different skill, none taught twice.
    (session,) = simulate_dataset(n_participants=1, n_sessions=1, random_state=0)
    trials = trial_recordings(session)
    assert len({t["skill"] for t in session.annotations["trials"]}) == len(trials) == 9
    res = learn_behavior_model(trials, embedder=embedder)
    assert len(res.model.skills()) == 1
    flag = res.warnings[0]  # first: it concerns the whole model
    assert flag.startswith("all 9 trials were learned as one skill") and "n_skills" in flag
    # Given the count, every cluster is a skill, however small (none is pruned), and nothing
    # is flagged.
    given = learn_behavior_model(trials, params=LearningParams(n_skills=9), embedder=embedder)
    assert len(given.model.skills()) == 9 and PRUNED not in given.model.trial_skill.values()
    assert given.model.params["skill_count"] == "cut"
    assert not any("learned as one skill" in w or "pruned" in w for w in given.warnings)
    assert "the data alone found 1 skill, not the 9 given: the count was the cut" in given.warnings
    assert score_clustering([session], given.model)["skills"]["accuracy"] >= 0.9  # measured 1.0


def test_arms_settled_elsewhere_in_each_trial_change_nothing_learned(
    small_dataset, embedder
) -> None:
    from backend.learning.executed import ExecutedActionMatcher, model_body_frames
    from backend.simulation import settle_arms

    demos = small_dataset[:2]
    trials = [t for d in demos for t in trial_recordings(d)]
    settled = [
        t
        for k, d in enumerate(demos)
        for t in trial_recordings(settle_arms(d, sd_m=0.05, random_state=k))
    ]
    base = learn_behavior_model(trials, embedder=embedder)
    moved = learn_behavior_model(settled, embedder=embedder)
    # The same actions, each trial's joints measured from its own rest: D_a moves by no more
    # than the rest's estimate does (the median of a trial's still frames, not the session's),
    # and the skills and behaviors are the same.
    spans = [(a.start_s, a.end_s) for a in base.model.actions]
    assert [(a.start_s, a.end_s) for a in moved.model.actions] == spans
    assert np.abs(moved.distances - base.distances).max() < 0.02  # measured 0.012
    np.testing.assert_array_equal(moved.model.behavior_of_action, base.model.behavior_of_action)
    # The stored body frames hold each trial's rest, so the matcher puts an action's joints
    # in the units of its unsettled twin (within the rest's estimate, measured 0.020
    # forearms), where the session's rest would leave them up to 0.54 forearms apart.
    assert all(f.trial_rest == {} for f in model_body_frames(base.model).values())
    assert all(len(f.trial_rest) == 9 for f in model_body_frames(moved.model).values())
    near = ExecutedActionMatcher(moved.model, distance=moved.distance, embedder=embedder)
    twin = ExecutedActionMatcher(base.model, distance=base.distance, embedder=embedder)
    for a, b in zip(moved.model.actions, base.model.actions, strict=True):
        np.testing.assert_allclose(
            near.joints_for_distance(a.joints, a.session_id, a.trial_index),
            twin.joints_for_distance(b.joints, b.session_id, b.trial_index),
            atol=0.03,
        )
    # With one rest per session the arms settled elsewhere cut other actions.
    fixed = learn_behavior_model(
        settled, embedder=embedder, params=LearningParams(moving_rest=False)
    )
    assert [(a.start_s, a.end_s) for a in fixed.model.actions] != spans


def test_trials_lost_to_the_tracker_keep_their_skills(small_dataset, embedder) -> None:
    from backend.simulation import lose_tracking

    # The wizard out of the tracker's view for a whole trial in each session: those actions'
    # gestures are unknown, not absent, so they are not near every action with like words.
    gone = [lose_tracking(d, whole_trials=1, random_state=k) for k, d in enumerate(small_dataset)]
    base = learn_behavior_model(
        [t for d in small_dataset for t in trial_recordings(d)], embedder=embedder
    )
    lost = learn_behavior_model([t for d in gone for t in trial_recordings(d)], embedder=embedder)
    assert sum("lost for the whole trial" in w for w in lost.warnings) == len(gone)
    b, s = score_clustering(small_dataset, base.model), score_clustering(gone, lost.model)
    # Measured: tracked 0.985 / 0.954 (12 skills); lost 0.870 / 0.863 (11), where leaving the
    # lost gesture terms out gave 0.466 / 0.450 (5 skills).
    assert b["skills"]["accuracy"] >= 0.95
    assert s["skills"]["accuracy"] >= 0.8 and s["behaviors"]["accuracy"] >= 0.8
    assert s["skills"]["clusters"] >= 10


def test_a_recogniser_that_reports_words_is_joined_by_the_gap(small_dataset, embedder) -> None:
    # Every utterance cut into words 0.1 s apart: no phrase is a complete utterance, so the
    # typicality of joins means nothing and the gap alone joins them. Measured: F1 / skills
    # 0.974 / 0.969 against 0.985 / 0.985 as recognised; each word stayed an action before
    # (0.289 / 0.084).
    demos = small_dataset
    words = [
        dataclasses.replace(d, robot_phrases=word_by_word(d.robot_phrases, gap_s=0.1))
        for d in demos
    ]
    assert sum(len(d.robot_phrases) for d in words) > 2 * sum(len(d.robot_phrases) for d in demos)
    trials = [t for d in words for t in trial_recordings(d)]
    res = learn_behavior_model(trials, embedder=embedder)
    base = learn_behavior_model([t for d in demos for t in trial_recordings(d)], embedder=embedder)
    seg, want = score_clustering(words, res.model), score_clustering(demos, base.model)
    assert seg["segmentation"]["f1"] >= want["segmentation"]["f1"] - 0.03
    assert seg["skills"]["accuracy"] >= want["skills"]["accuracy"] - 0.05
