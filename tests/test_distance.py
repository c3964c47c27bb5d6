"""The action distance D_a (eq. 3-4) and its DTW kernel."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import tslearn.metrics
from dtaidistance import dtw_ndim

from backend.learning.distance import (
    ActionDistance,
    active_part,
    dtw_matrix,
    dtw_pairs,
    mirror_arms,
    one_arm_as_right,
)


def _random_segments(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [
        np.cumsum(rng.normal(size=(int(rng.integers(5, 60)), 12)), axis=0) * 0.01 for _ in range(n)
    ]


def test_dtw_equals_tslearn_on_random_and_real_pairs(msr_gestures) -> None:
    segs = _random_segments(30) + [g["frames"] for g in msr_gestures[::25]]
    rng = np.random.default_rng(1)
    pairs = rng.integers(0, len(segs), size=(60, 2))
    ours = dtw_pairs(segs, segs, pairs)
    ref = np.array([tslearn.metrics.dtw(segs[i], segs[j]) for i, j in pairs])
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-12)


def test_dtw_matrix_equals_dtaidistance_and_is_symmetric() -> None:
    segs = _random_segments(25, seed=3)
    ours = dtw_matrix(segs)
    ref = dtw_ndim.distance_matrix_fast(segs, ndim=12, parallel=False)
    iu = np.triu_indices(len(segs), k=1)
    np.testing.assert_allclose(ours[iu], ref[iu], rtol=1e-10)
    np.testing.assert_array_equal(ours, ours.T)
    assert np.all(np.diag(ours) == 0)
    cross = dtw_matrix(segs[:4], segs[4:9])
    np.testing.assert_allclose(cross, ours[:4, 4:9], rtol=1e-12)


def test_paper_weighting_is_eq_3_and_4(embedder) -> None:
    rng = np.random.default_rng(0)
    j1 = np.cumsum(rng.normal(size=(30, 12)), axis=0) * 0.01
    j2 = np.cumsum(rng.normal(size=(45, 12)), axis=0) * 0.01
    e1, e2 = embedder.embed(["good job", "how am i feeling"])
    metric = ActionDistance(
        weighting="paper", term_scale="median", dtw_normalization="min", missing_phrase_distance=1.0
    )
    metric.gesture_scale_, metric.verbal_scale_, metric.n_fit_actions_ = 0.5, 0.8, 2
    d = metric.pairwise([(j1, e1)], [(j2, e2)])[0, 0]
    from backend.learning.distance import mean_activity

    g = mean_activity(j1, rate_hz=20.0) + mean_activity(j2, rate_hz=20.0)
    alpha, beta = (1 / 0.5) * g / (g + 1), (1 / 0.8) * 1 / (g + 1)
    expect = alpha * tslearn.metrics.dtw(j1, j2) / 30 + beta * np.linalg.norm(e1 - e2)
    assert d == pytest.approx(expect, rel=1e-9)
    # No phrase on either side: V = 0, so the gesture term alone with alpha = c.
    d0 = metric.pairwise([(j1, None)], [(j2, None)])[0, 0]
    assert d0 == pytest.approx(2.0 * tslearn.metrics.dtw(j1, j2) / 30, rel=1e-9)
    # One phrase missing: the literal reading compares with the zero vector, distance 1.
    d1 = metric.pairwise([(j1, None)], [(j2, e2)])[0, 0]
    assert d1 == pytest.approx(alpha * tslearn.metrics.dtw(j1, j2) / 30 + beta * 1.0, rel=1e-9)


def _actions(embedder, scale: float) -> list[tuple[np.ndarray, np.ndarray | None]]:
    rng = np.random.default_rng(5)
    texts = ["good job", "great job", "how am i feeling", None, "do this", "who flies a plane"]
    embs = [None if t is None else embedder.embed([t])[0] for t in texts]
    return [
        (np.cumsum(rng.normal(size=(20 + 7 * k, 12)), axis=0) * 0.01 * scale, e)
        for k, e in enumerate(embs)
    ]


def test_unit_free_weighting_does_not_depend_on_joint_units(embedder) -> None:
    metres, millimetres = _actions(embedder, 1.0), _actions(embedder, 1000.0)
    d_m = ActionDistance().fit(metres).pairwise(metres)
    d_mm = ActionDistance().fit(millimetres).pairwise(millimetres)
    np.testing.assert_allclose(d_m, d_mm, rtol=1e-9)
    paper = {"weighting": "paper", "term_scale": "median", "dtw_normalization": "min"}
    p_m = ActionDistance(**paper).fit(metres).pairwise(metres)
    p_mm = ActionDistance(**paper).fit(millimetres).pairwise(millimetres)
    assert not np.allclose(p_m, p_mm, rtol=1e-3)  # eq. 4 mixes a speed with a count


def test_either_pair_activity_weighs_a_gesture_against_none_as_two_gestures() -> None:
    rng = np.random.default_rng(1)
    segs = [np.cumsum(rng.normal(size=(30, 12)), axis=0) * 0.01 for _ in range(3)]
    emb = [np.eye(4)[0], np.eye(4)[1], np.eye(4)[2]]
    metric = ActionDistance()
    packed = metric.prepare(segs, emb, gesture_share=[0.6, 0.6, 0.0])
    metric.fit(packed)
    summed, _ = metric.weights(packed)
    either, beta = metric.weights(packed, pair_activity="either")
    assert summed[0, 2] < summed[0, 1]  # eq. 4: a still action halves G
    assert either[0, 2] == pytest.approx(either[0, 1]) == pytest.approx(summed[0, 1])
    assert beta[0, 2] == pytest.approx(beta[0, 1])
    with pytest.raises(ValueError, match="pair_activity"):
        metric.weights(packed, pair_activity="mean")


def test_active_part_is_where_a_hand_leaves_rest() -> None:
    frames = np.zeros((40, 12))
    frames[10:20, 6:9] = [0.0, 0.3, 0.8]  # the right hand 0.85 forearms out
    frames[15, 0:3] = [0.0, 0.0, 0.2]  # the left hand stirs, not far
    part = active_part(frames, reach=0.5, pad_frames=2)
    assert part is not None and len(part) == 14
    np.testing.assert_array_equal(part, frames[8:22])
    assert active_part(frames, reach=0.9) is None
    assert active_part(np.zeros((0, 12)), reach=0.5) is None


def test_one_to_many_matches_pairwise_and_handles_missing_modalities(embedder) -> None:
    acts = _actions(embedder, 1.0)
    acts.append((np.zeros((0, 12)), embedder.embed(["good job"])[0]))  # tracking lost
    metric = ActionDistance(term_scale="median").fit(acts)
    full = metric.pairwise(acts)
    assert np.isfinite(full).all() and np.allclose(full, full.T) and np.all(np.diag(full) == 0)
    table = metric.prepare([a[0] for a in acts], [a[1] for a in acts])
    for k in range(len(acts)):
        row = metric.one_to_many(acts[k], table)
        # Off the diagonal: two lost gestures are as unknown as one (only self is 0).
        off = np.arange(len(acts)) != k
        np.testing.assert_allclose(row[off], full[k][off], rtol=1e-12, atol=1e-12)
    # Without joints the gesture is unknown: the median fitted pair's term, whatever the other
    # action did, so the same phrase is not distance 0.
    g, _, alpha, _ = metric.terms(acts)
    np.testing.assert_allclose(g[-1, :-1], metric.gesture_scale_)
    assert full[-1, 0] == pytest.approx(alpha[-1, 0] * metric.gesture_scale_)
    assert full[-1, 0] > 0
    # Default: a phrase against no phrase counts as an unrelated phrase (sqrt 2 before scaling).
    _, v, _, _ = metric.terms(acts)
    assert v[3, 0] == pytest.approx(math.sqrt(2.0))
    assert metric.verbal_scale_ > 0 and metric.gesture_scale_ > 0


def test_a_lost_gesture_is_neither_near_nor_far(embedder) -> None:
    # Waves, claps and raised arms under the same words, and the same words with tracking lost:
    # by motion the lost action is as near one gesture as another, at the typical (median)
    # pair's gesture term: farther than any like pair, nearer than the farthest unlike one.
    # (Leaving its gesture term out put it at 0 from every "do this".)
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 2.0 * np.pi, 40)[:, None]
    wave, clap, raised = np.zeros((40, 12)), np.zeros((40, 12)), np.zeros((40, 12))
    wave[:, 6:9] = np.hstack([0.2 * np.sin(3 * t), 0.1 + 0 * t, 0.5 + 0 * t])
    clap[:, [0, 6]] = np.hstack([0.15 * np.cos(2 * t), -0.15 * np.cos(2 * t)])
    raised[:, [2, 8]] = 0.6 * np.sin(t / 2)
    do_this = embedder.embed(["do this"])[0]
    acts = [
        (g + rng.normal(scale=0.01, size=g.shape), do_this)
        for g in (wave, clap, raised)
        for _ in range(4)
    ]
    acts.append((np.zeros((0, 12)), do_this))
    like = np.kron(np.eye(3), np.ones((4, 4))).astype(bool) & ~np.eye(12, dtype=bool)
    for metric in (ActionDistance(), ActionDistance(weighting="paper", term_scale="median")):
        d = metric.fit(acts).pairwise(acts)
        g, _, _, _ = metric.terms(acts)
        np.testing.assert_allclose(g[12, :12], g[12, 0])
        assert d[:12, :12][like].max() < d[12, :12].min()
        assert d[12, :12].max() < d[:12, :12][~like].max()
    again = ActionDistance.from_dict(metric.to_dict())
    np.testing.assert_allclose(again.pairwise(acts), d)


def test_to_dict_round_trip(embedder) -> None:
    acts = _actions(embedder, 1.0)
    metric = ActionDistance(gesture_weight=2.0).fit(acts)
    again = ActionDistance.from_dict(metric.to_dict())
    np.testing.assert_allclose(again.pairwise(acts), metric.pairwise(acts))


def test_a_one_arm_gesture_is_as_near_its_other_arm_twin_as_itself(msr_gestures) -> None:
    by_label = {g["label"]: np.asarray(g["frames"], dtype=np.float64) for g in msr_gestures}
    wave, waves, clap = by_label["high_arm_wave"], by_label["two_hand_wave"], by_label["hand_clap"]
    left_wave = mirror_arms(wave)  # the same wave made with the left arm
    actions = [(wave, None), (left_wave, None), (waves, None), (clap, None)]
    mirrored = ActionDistance(weighting="constant").fit(actions).pairwise(actions)
    literal = ActionDistance(weighting="constant", mirror_one_arm=False).fit(actions)
    literal_d = literal.pairwise(actions)
    assert mirrored[0, 1] == pytest.approx(0.0, abs=1e-12)
    assert literal_d[0, 1] > 0.5 * literal_d[0, 2]
    # Two-arm gestures, and one-arm ones already on the right, are left as they are.
    for joints in (wave, waves, clap):
        assert one_arm_as_right(joints) is joints
    np.testing.assert_allclose(one_arm_as_right(left_wave), wave)


def test_a_metric_stored_before_mirroring_keeps_comparing_arms_as_they_are() -> None:
    stored = ActionDistance().to_dict()
    del stored["params"]["mirror_one_arm"]
    assert ActionDistance.from_dict(stored).mirror_one_arm is False
    assert ActionDistance.from_dict(ActionDistance().to_dict()).mirror_one_arm is True


def test_one_to_many_is_fast_enough_for_the_live_policy(embedder) -> None:
    rng = np.random.default_rng(2)
    texts = [f"phrase number {k % 40}" for k in range(300)]
    embs = embedder.embed(texts)
    joints = [
        np.cumsum(rng.normal(size=(int(rng.integers(20, 120)), 12)), axis=0) * 0.01
        for _ in range(300)
    ]
    metric = ActionDistance().fit(list(zip(joints, embs, strict=True)))
    table = metric.prepare(joints, list(embs))
    query = (np.cumsum(rng.normal(size=(80, 12)), axis=0) * 0.01, embs[3])
    metric.one_to_many(query, table)  # compile / warm
    times = []
    for _ in range(15):
        t0 = time.perf_counter()
        metric.one_to_many(query, table)
        times.append(time.perf_counter() - t0)
    # The target is 5 ms p50 (benchmarks/bench_learning.py); the bound leaves room for a busy CI box.
    assert float(np.median(times)) < 0.05


def test_small_batches_embed_on_one_thread_and_agree_with_batches(embedder) -> None:
    import torch

    from backend.learning.embedding import PhraseEmbedder, load_sentence_model

    seen: list[int] = []
    before = torch.get_num_threads()
    fresh = PhraseEmbedder(model=embedder.model)
    st = load_sentence_model(fresh.model)
    original = st.encode

    def spy(*args, **kwargs):  # what torch runs the encoding with
        seen.append(torch.get_num_threads())
        return original(*args, **kwargs)

    st.encode = spy
    try:
        one = fresh.embed(["touch your nose please"])
        many = fresh.embed([f"phrase number {i}" for i in range(40)] + ["touch your nose please"])
    finally:
        del st.encode
    assert seen[0] == 1 and torch.get_num_threads() == before
    assert seen[1] == before  # a learning-sized batch keeps torch's threads
    # One thread or many, the vectors are the same.
    again = PhraseEmbedder(model=embedder.model).embed(["touch your nose please"])
    assert np.allclose(one, again) and np.allclose(one[0], many[-1])
