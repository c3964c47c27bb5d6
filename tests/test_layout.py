"""The cluster map's layout: classical MDS keeps distances it can keep, and says how well."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist, squareform

from backend.learning.layout import ActionMap, ClassicalMDS


def test_points_in_the_plane_come_back_up_to_a_rigid_motion() -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(30, 2)) * [3.0, 1.0]
    d = squareform(pdist(points))
    layout = ClassicalMDS(n_components=2).fit(d)
    assert np.allclose(squareform(pdist(layout.embedding_)), d, atol=1e-9)
    assert layout.explained_ratio_ == pytest.approx(1.0)
    # the longer axis of the cloud comes first
    assert layout.eigenvalues_[0] > layout.eigenvalues_[1] > 0


def test_higher_dimensional_distances_are_drawn_as_well_as_two_axes_allow() -> None:
    rng = np.random.default_rng(1)
    points = rng.normal(size=(40, 6))
    d = squareform(pdist(points))
    layout = ClassicalMDS().fit(d)
    assert 0.2 < layout.explained_ratio_ < 0.8
    drawn = pdist(layout.embedding_)
    # a projection: no pair is drawn farther apart than it is
    assert (drawn <= squareform(d, checks=False) + 1e-9).all()
    assert np.corrcoef(drawn, squareform(d, checks=False))[0, 1] > 0.5


def test_the_same_distances_draw_the_same_picture() -> None:
    rng = np.random.default_rng(2)
    d = squareform(pdist(rng.normal(size=(12, 3))))
    a = ClassicalMDS().fit(d).embedding_
    perm = rng.permutation(12)
    b = ClassicalMDS().fit(d[np.ix_(perm, perm)]).embedding_
    # relabelling the points does not flip or turn the picture
    assert np.allclose(a[perm], b, atol=1e-9)


@pytest.mark.parametrize("n", [0, 1, 2])
def test_tiny_skills_still_get_finite_coordinates(n: int) -> None:
    d = np.full((n, n), 2.0)
    np.fill_diagonal(d, 0.0)
    xy = ClassicalMDS().fit_transform(d)
    assert xy.shape == (n, 2) and np.isfinite(xy).all()
    if n == 2:
        assert np.linalg.norm(xy[0] - xy[1]) == pytest.approx(2.0)


def test_bad_distances_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="square"):
        ClassicalMDS().fit(np.zeros((3, 2)))
    d = np.zeros((3, 3))
    d[0, 2] = np.nan
    with pytest.raises(ValueError, match=r"finite.*\(0, 2\)"):
        ClassicalMDS().fit(d)
    with pytest.raises(ValueError, match="n_components"):
        ClassicalMDS(n_components=0).fit(np.zeros((2, 2)))


def test_the_map_spreads_a_behavior_whose_actions_are_all_alike() -> None:
    """Seven actions about equally alike (a simplex, which classical MDS stacks on one spot)
    beside three far ones: the drawn map keeps them apart from each other and from the rest."""
    rng = np.random.default_rng(3)
    d = np.full((10, 10), 0.85) + rng.uniform(-0.05, 0.05, (10, 10))
    d[:7, :7] = 0.18 + rng.uniform(-0.03, 0.03, (7, 7))
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    classical = ClassicalMDS().fit(d).embedding_
    picture = ActionMap().fit(d)
    near = pdist(picture.embedding_[:7])
    far = np.linalg.norm(picture.embedding_[:7, None] - picture.embedding_[None, 7:], axis=2)
    assert near.min() > 0.05 > pdist(classical[:7]).min()  # no two dots on one spot
    assert np.median(near) < 0.5 * np.median(far)  # and still one group
    assert 0 <= picture.stress_ < 0.3 and picture.fit_word_ in ("good", "fair", "poor")
    again = ActionMap().fit(d)
    assert np.array_equal(again.embedding_, picture.embedding_)  # no randomness


def test_the_map_of_points_in_the_plane_is_exact() -> None:
    rng = np.random.default_rng(4)
    d = squareform(pdist(rng.normal(size=(25, 2))))
    picture = ActionMap().fit(d)
    assert picture.stress_ < 1e-3 and picture.fit_word_ == "excellent"
    for n in (0, 1, 2):
        assert ActionMap().fit(np.zeros((n, n))).embedding_.shape == (n, 2)
    with pytest.raises(ValueError, match="square"):
        ActionMap().fit(np.zeros((2, 3)))


def test_a_learned_skill_is_drawn_in_the_geometry_its_behaviors_were_cut_on() -> None:
    """The default preset's stage 3 reweighs D_a's gesture part per skill so the S^D stands
    apart; the map's distances are those, and the S^D does stand apart better in them."""
    from sklearn.metrics import silhouette_score

    from backend.learning.embedding import PhraseEmbedder
    from backend.learning.executed import action_distances, trial_openings
    from backend.learning.layout import skill_distances
    from backend.learning.pipeline import learn_behavior_model
    from backend.learning.recordings import trial_recordings
    from backend.learning.refinements import GESTURE_WEIGHTS
    from backend.simulation import simulate_dataset
    from backend.simulation.config import SimulationConfig

    config = SimulationConfig(skills=("imitation_wave", "wh_cow"))
    demos = simulate_dataset(
        n_participants=2, n_sessions=2, n_trials=6, random_state=3, config=config
    )
    emb = PhraseEmbedder()
    res = learn_behavior_model([t for d in demos for t in trial_recordings(d)], embedder=emb)
    model, metric = res.model, res.distance
    opens = trial_openings(model)
    weights = []
    for skill in sorted(set(model.skill_of_action) - {-1}):
        idx = np.flatnonzero(model.skill_of_action == skill)
        plain, none = skill_distances(model, idx, distance=metric, embedder=emb, reweigh=False)
        assert none is None
        assert np.allclose(plain, action_distances(model, idx, distance=metric, embedder=emb))
        cut_on, weight = skill_distances(model, idx, distance=metric, embedder=emb, reweigh=True)
        assert weight in GESTURE_WEIGHTS
        weights.append(weight)
        labels = opens[idx].astype(int)
        if 2 <= labels.sum() <= len(idx) - 2:
            assert (
                silhouette_score(cut_on, labels, metric="precomputed")
                >= silhouette_score(plain, labels, metric="precomputed") - 1e-9
            )
    assert len(weights) >= 2
