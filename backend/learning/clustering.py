"""Two-stage clustering of actions into behaviors and target skills (paper §IV-C 2-3).

1. Per trial, hierarchical agglomerative clustering (HAC) of its actions by D_a gives the
   trial's behavior set B_k.
2. Behavior distance D_b(b1, b2): the mean D_a over all pairs of their actions. Behavior-set
   distance D_B(B1, B2): the min-cost one-to-one assignment of behaviors (Hungarian
   algorithm) on the D_b matrix, its cost divided by ``min(|B1|, |B2|)``. HAC of the trials by
   D_B gives the target skills; very small skill clusters are pruned.
3. All actions of a skill are re-clustered by HAC into the skill's final behaviors.

The building blocks (dendrograms, where to cut them, neighbour graphs, D_b and D_B) are in
:mod:`backend.learning.hac`; the rules the default preset adds are in
:mod:`backend.learning.refinements`.

Refinements the default preset switches on (see :class:`TwoStageClustering`):

* ``opening_weight``: the behavior holding the trial's first action (the S^D, which names
  the skill) weighs that many times the others in D_B; praise and rewards, shared by every
  skill, no longer drown it.
* ``set_distance="chamfer"``: D_B as the symmetric weighted mean of each behavior's best
  match in the other trial, so every behavior of both trials counts (with the min-size
  normalisation a trial holding one generic behavior sits close to all others: a hub).
* ``skill_graph="snn"``: the skill tree is built on shared-nearest-neighbour distances of
  D_B (robust to skills whose trials vary a lot); ``skill_neighbors="multiscale"`` averages
  them over neighbourhood sizes 4..sqrt(n) (:func:`skill_graph_distances`);
  ``skill_score`` says where the cut's silhouette is judged: ``"distances"`` (D_B: under-
  splits, D_B's within-skill spread hides skills SNN separates, 8-10 of 12 found on
  simulated data), ``"graph"`` (the SNN distances the tree was built on: splits better, but
  shatters clusters much larger than the neighbourhoods, ARI 0.06-0.2 on two or four blobs
  of 36-72 points) or ``"both"`` (the mean of the two silhouettes: a cut must hold in both
  geometries; the best with the SNN graph).
* ``skill_graph="action_knn"`` (the default): the skill tree is built on trial distances from
  where each action's nearest actions in other trials lie
  (:func:`action_neighbor_trial_distances`): a skill's gesture done in several styles, or its
  S^D worded by two wizards, keeps its trials apart on average, but each action's nearest
  neighbours still come from its skill. Its cut is judged on D_B (``skill_score="distances"``:
  on the 9 simulated datasets of ``clustering_sweep.py`` "both" gives 0.929 skill accuracy,
  "graph" 0.381, against 0.934).
* ``shared_behaviors``: actions whose ``sqrt(n)`` nearest actions lie mostly in other skills,
  spread over at least half of them, are one behavior per skill (praise in many wordings);
  a trial's opening action (its S^D) never is, even when sibling skills share its words.
* ``behavior_modality="opening"``: per skill, D_a's gesture part is reweighed against its
  verbal part so the trial-opening actions stand apart best (:func:`reweigh_by_opening`).
* ``opening_split``: a stage-3 behavior holding S^D and prompt is split along its own
  dendrogram where one subtree is significantly richer in trial-opening actions
  (:func:`split_by_opening`).
* ``behavior_cap="trial"``: stage 3's silhouette search for a skill goes up to the most
  stage-1 behaviors one of its trials shows, plus ``behavior_cap_slack`` (alternative
  consequences, e.g. one reward of three per trial), not to a fixed 12: tight wording
  variants no longer win the silhouette as separate behaviors.
* ``wording_roles`` reads a wording heard once as the often-heard wording of its skill it is
  spelled almost like (:data:`RESPELL_SIMILARITY`): speech-to-text turns "what am i feeling"
  into "what the am feeling" once, and that S^D re-delivered mid-trial was taken for a prompt.
  A wording its skill never opened a trial with is judged by all skills' uses (an S^D variant
  a skill used only to re-deliver its S^D opens trials of its siblings). A trial of one
  action shows no order, so it marks no wording as an opening (a praise alone in a "trial"
  whose S^D the recogniser dropped made every praise so worded in its skill an S^D; 45
  datasets and folds: behaviors better on 9, worse on none).
  ``prompt_min_silhouette=0.7`` (the default preset): what is left, a skill's prompts, splits
  only on strong structure (Kaufman & Rousseeuw's 0.71-1.0) instead of any (above 0.25): a
  wizard rewords and escalates prompts ("say sad", "i am sad", with or without the display),
  and each pure fragment split off costs as much as a wrong action (``clustering_sweep.py``:
  behaviors 0.912 -> 0.919 on main, 0.880 -> 0.887 on fresh, better or equal on all 19).
  Prompt types that differ strongly (a spoken and a modelled prompt) still split; the repair
  page splits the others.
  With ``prompted`` (the wizard's prompt button, :func:`~backend.learning.recordings.prompted_actions`)
  an action the button was pressed for is a prompt whatever its words (a wh-question asked
  again with the answer modelled is worded like the S^D); and where a skill's prompts are so
  marked, an unpressed mid-trial action worded like neither its S^D nor its consequences is
  the S^D re-delivered when its nearest labelled action in D_a is an S^D, not a pressed
  prompt (:func:`redelivered_openings`; a re-delivery is often worded as only it is, and a
  once-heard wording says nothing by itself). Where no more than half the candidates are so
  judged, the button is taken to mark only some prompts and nothing changes (with half the
  presses dropped at random the unguarded rule cost 0.945 -> 0.923). 45 datasets and folds:
  behaviors 0.947 -> 0.953 on the sweep, 0.938 -> 0.947 on the folds, none lower.
  With ``rewards`` (the wizard's reward button, :func:`~backend.learning.recordings.rewards_of_actions`)
  a skill's consequences given with the same reward are one behavior, another reward another
  (never the shared praise, however near other skills' praise their words sit).
* ``skill_cut_tolerance``: the skill cut is the finest whose silhouette is within half a
  standard error of the best (``silhouette_cut(tolerance_se=...)``); ``min_skill_share``: a
  "skill" of fewer than half the median skill's trials gives its trials to their nearest
  skills (:func:`absorb_small_clusters`). Silhouettes of 10 to 14 skills differ by less than
  their noise on protocol data, and the costs are not symmetric: two skills merged cost a
  whole skill's trials (and every suggestion for one of them), a split costs the trials
  split off; a split-off fragment of a few trials is what the second rule takes back.
* ``skill_split_ratio``: the silhouette is judged on D_B, where two skills told apart by one
  cue (the displayed emotion, the gesture to imitate) sit close because every other behavior
  of theirs matches; the neighbour graph still holds them apart. So the cut goes finer while
  each merge undone joined clusters with less than 0.15 of their own affinity in common
  (:func:`split_separated_merges`). On the 19 datasets of ``clustering_sweep.py``, merges
  of two skills had a median ratio of 0.10, merges of one skill's halves a 5th percentile
  of 0.19; the rule found 6 of 6 skills where the silhouette alone chose 4.
* ``gesture_split``: the imitation skills share their words ("do this", "copy me") and differ
  only by the gesture, and in the whole D_a's graph the words' noise hides it (with nine
  trials a skill, the wave and touch-head skills merged in 11 of 24 training folds of
  ``bench_policy.py``); the same rule read on the gesture part's own neighbour graph holds
  them apart (seed 0 without P01: cross affinity 0.02 of within, where the whole graph gave
  0.18). A merge is undone when either graph holds it apart; 2 of the 11 folds still merge.
  Those 24 folds: skills 0.934 -> 0.964, behaviors 0.908 -> 0.936; the 21 sweep datasets
  0.961 -> 0.965 / 0.936 -> 0.940, none lower.
* ``settle_trials``: a dendrogram never undoes a merge, so a trial joined early to the wrong
  subtree stays there; after the cut, a trial moves to the skill both D_B and the skill
  graph put it nearest on average, where that is not its own (:func:`settle_trials`). On the
  21 datasets of ``clustering_sweep.py``: 13 trials moved to their skill, 3 away from it;
  skills 0.958 -> 0.961, behaviors 0.934 -> 0.936.
* ``join_wizard_halves``: where several wizards taught the same skills, each in their own
  wording and gestures, a skill can come out as one cluster per wizard; after the cut, two
  clusters each of one wizard's trials (different wizards) that are each other's nearest in
  the skill graph or D_B are joined (:func:`join_wizard_halves`; it stays off where every
  cluster is one wizard's). Two-wizard m9 15 -> 12 skills (0.841 -> 0.963); on 8 new
  multi-wizard datasets no setting was chosen on, skills 0.907 -> 0.926 (two better, none
  worse); single-wizard data is unchanged. Since the fifteenth session a cluster's wizards
  are those holding over a fifth of it, clusters with no wizard in common are the
  candidates (a wizard's own wording can bind two of their skills closer than one skill's
  parts), and rounds repeat on the joined clusters (a skill three wizards taught; two
  skills split by two wizards): real-motion multi-wizard datasets 0.882 -> 0.919, keyframed
  wizards 0.967 -> 0.972, the other groups identical. With the count given (``n_skills``),
  joining used to leave fewer skills than asked for; the cut is now made finer until the
  joined clusters number the count (seventeenth session; count 12 given, group means:
  recorded 0.922 -> 0.956, recorded-fresh 0.889 -> 0.933, wizards 0.962 -> 0.973, fresh
  0.959 -> 0.972, wizards-fresh 0.931 -> 0.938, main unchanged; 12 of the 13 datasets that
  were short of the count up, rec47 0.886 -> 0.882).
* ``min_silent_behavior_share``: an all-silent behavior seen in fewer than a third of its
  skill's trials is the wizard's incidental motion (scratching, a hand on a hip between
  actions), pruned so trial histories skip it (:func:`prune_incidental_behaviors`): on the
  21 sweep datasets behavior accuracy is unchanged and the behavior count nearer the truth
  (seed 0: 47 -> 40 for 38).
* ``skill_partitions`` (:meth:`TwoStageClustering.fit`; the pipeline's ``skill_views``):
  the skills are also found on two variants of D_a (:func:`~backend.learning.pipeline.skill_view_parts`:
  the gesture term on each action's active part; G counting a gesture in either action),
  and the partition the other two agree with most is kept (:func:`median_partition`).
  Which balance of gesture and words tells sibling skills apart varies with the wizard; a
  variant's single failure is outvoted. ``clustering_sweep.py``, skill accuracy: the 21
  datasets 0.971 -> 0.975 (a13 0.865 -> 0.974, s8 0.954 -> 0.924), the 24 folds 0.964 ->
  0.968, the multi-wizard sets 0.965 -> 0.967 and 0.924 -> 0.941.
* ``discriminative``: inverse-trial-frequency weights ``log(K / n_b)`` (off by default: with
  praise worded a dozen ways each wording is as rare as an S^D).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from backend.learning.hac import (
    CUT_RULES,
    LINKAGES,
    MIN_SILHOUETTE,
    action_neighbor_trial_distances,
    behavior_distances,
    behavior_set_distance,
    chamfer_matrix,
    choose_cut,
    labels_at,
    linkage_tree,
    shared_neighbor_distances,
    skill_graph_distances,
)
from backend.learning.params import check_choice
from backend.learning.refinements import (
    RESPELL_SIMILARITY,
    SIBLING_OPENING_SHARE,
    absorb_small_clusters,
    cross_skill_spread,
    foreign_skill_count,
    join_wizard_halves,
    median_partition,
    prune_incidental_behaviors,
    redelivered_openings,
    reweigh_by_opening,
    settle_trials,
    split_by_opening,
    split_separated_merges,
    worded_like,
)
from backend.learning.segmentation import otsu_threshold


@dataclass
class TrialBehaviors:
    """Stage-1 result of one trial: its actions (global indices) grouped into behaviors."""

    actions: np.ndarray
    labels: np.ndarray

    def behaviors(self) -> list[np.ndarray]:
        return [self.actions[self.labels == k] for k in range(int(self.labels.max(initial=-1)) + 1)]


class TwoStageClustering:
    """Actions -> behaviors per trial -> target skills -> final behaviors per skill.

    Parameters
    ----------
    linkage:
        HAC linkage for all three levels (``"average"``: D_b of the paper is itself an average).
    action_cut, skill_cut, behavior_cut:
        Cut rules (:func:`choose_cut`) for stage 1, the skill dendrogram and stage 3.
    action_threshold, skill_threshold, behavior_threshold:
        Heights for ``"threshold"`` rules (units of D_a / D_B).
    n_skills:
        Number of skills for ``skill_cut="n_clusters"``.
    discriminative:
        Weight behaviors by inverse trial frequency in D_B (see the module docstring).
    min_skill_trials:
        Skill clusters with fewer trials are pruned (their actions get ``PRUNED``), unless
        the count was given (``skill_cut="n_clusters"``).
    max_behaviors_per_skill:
        Upper bound of the silhouette search in stage 3.
    skill_cut_tolerance:
        ``tolerance_se`` of the skill cut's silhouette search (:func:`silhouette_cut`): the
        finest cut within that many standard errors of the best. Two skills merged cost a
        therapist a whole skill's trials and make every suggestion for one of them wrong; a
        skill split by mistake costs only the trials split off.
    min_skill_share:
        A skill holding fewer trials than this share of the median skill's is a few odd
        trials, not a target skill a therapist taught over sessions: each of its trials joins
        the skill it is nearest to on average (in the graph the skill tree was built on).
    skill_split_ratio:
        After the silhouette cut, cut finer while the merge undone joined two clusters whose
        cross affinity in the skill graph is below this share of their within affinity
        (:func:`split_separated_merges`; ``0``: off; needs a ``skill_graph``).
    gesture_split:
        ``skill_split_ratio`` also undoes a merge that the action-neighbour graph of D_a's
        gesture part alone holds apart (needs ``modality_terms`` in :meth:`fit`).
    settle_trials:
        After the cut, a trial moves to another skill where both D_B and the skill graph put
        it nearer that skill than its own (:func:`settle_trials`; needs a ``skill_graph``).
    join_wizard_halves:
        After the cut, two clusters each of one wizard's trials (not the same wizard's) that
        are each other's nearest in D_B or the skill graph are one skill
        (:func:`join_wizard_halves`; needs ``wizards`` in :meth:`fit`). With ``n_skills``
        given, the cut is made finer until the joined clusters number ``n_skills``.
    prompt_min_silhouette:
        With ``wording_roles``, the mean silhouette a cut of a skill's prompts (its actions
        worded neither like its S^D nor like its consequences) must exceed to split them.
    min_silent_behavior_share:
        A behavior made only of silent actions (no robot phrase) and seen in fewer than this
        share of its skill's trials is incidental motion (the wizard scratching, adjusting
        their arms between actions), not a demonstrated behavior: its actions are pruned,
        so trial histories skip them. A behavior the wizard shows on purpose recurs: a
        gesture-only prompt is given in many trials of its skill (needs ``phrases`` in
        :meth:`fit`; ``0``: off).
    wording_roles:
        Stage 3 reads roles from where each wording comes in trials (:func:`worded_like`): a
        skill's S^D-worded actions are one behavior; its consequence-worded actions and its
        others (prompts) are clustered apart; only consequence-worded actions can be shared
        praise (needs ``phrases`` in :meth:`fit`).

    Fitted attributes
    -----------------
    same_behavior_threshold_:
        The stage-1 cut height in D_a units (shared by all trials).
    trial_behaviors_:
        Per trial, its stage-1 behavior set.
    behavior_weights_:
        Per trial, the IDF weight of each stage-1 behavior (ones when not discriminative).
    skill_distances_:
        ``(K, K)`` D_B between trials.
    skill_graph_distances_:
        ``(K, K)`` the distances the skill tree was built on (``skill_graph``: the trials'
        neighbour graph; ``inf`` for trials without actions).
    trial_skill_:
        Skill id per trial (``-1`` pruned), ids ``0..S-1`` by decreasing size.
    skill_of_action_, behavior_of_action_:
        Per action (``-1`` pruned); behavior ids are global.
    skill_partition_:
        Which partition the skills came from: ``0`` the one of ``distances``, ``i`` the
        ``i``-th of ``skill_partitions``.
    opening_worded_, closing_worded_:
        Per action: it opens its trial or (``wording_roles``) is worded like an opening
        action of its skill; (``wording_roles``) it is worded like the actions that end
        their trials, and not like an opening (:func:`worded_like`).
    """

    def __init__(
        self,
        *,
        linkage: str = "average",
        action_cut: str = "otsu",
        skill_cut: str = "silhouette",
        behavior_cut: str = "silhouette",
        action_threshold: float | None = None,
        skill_threshold: float | None = None,
        behavior_threshold: float | None = None,
        n_skills: int | None = None,
        discriminative: bool = True,
        min_skill_trials: int = 2,
        max_behaviors_per_skill: int = 12,
        skill_graph: str = "none",
        behavior_graph: str = "none",
        opening_weight: float | None = None,
        shared_behaviors: bool = False,
        set_distance: str = "hungarian",
        skill_score: str = "distances",
        skill_neighbors: int | str | None = None,
        opening_split: bool = False,
        behavior_cap: str = "fixed",
        behavior_cap_slack: int = 0,
        opening_alpha: float = 0.01,
        behavior_modality: str = "fixed",
        wording_roles: bool = False,
        skill_cut_tolerance: float = 0.0,
        min_skill_share: float = 0.0,
        skill_split_ratio: float = 0.0,
        settle_trials: bool = False,
        join_wizard_halves: bool = False,
        gesture_split: bool = False,
        prompt_min_silhouette: float = MIN_SILHOUETTE,
        min_silent_behavior_share: float = 0.0,
    ) -> None:
        # Refused here, not minutes into a fit: learning parameters arrive from the CLI and REST.
        for name, value, allowed in (
            ("linkage", linkage, LINKAGES),
            ("action_cut", action_cut, ("otsu", "log_otsu", "threshold")),
            ("skill_cut", skill_cut, CUT_RULES),
            ("behavior_cut", behavior_cut, CUT_RULES),
            ("skill_graph", skill_graph, ("none", "snn", "action_knn")),
            ("behavior_graph", behavior_graph, ("none", "snn")),
            ("set_distance", set_distance, ("hungarian", "chamfer")),
            ("skill_score", skill_score, ("distances", "graph", "both")),
            ("behavior_cap", behavior_cap, ("fixed", "trial")),
            ("behavior_modality", behavior_modality, ("fixed", "opening")),
        ):
            check_choice(name, value, allowed)
        for cut, rule, threshold in (
            ("action_cut", action_cut, action_threshold),
            ("skill_cut", skill_cut, skill_threshold),
            ("behavior_cut", behavior_cut, behavior_threshold),
        ):
            if rule == "threshold" and threshold is None:
                raise ValueError(f"{cut}='threshold' needs {cut.split('_')[0]}_threshold")
        if skill_cut == "n_clusters" and n_skills is None:
            raise ValueError("skill_cut='n_clusters' needs n_skills")
        if not (
            skill_neighbors is None
            or skill_neighbors == "multiscale"
            or (
                isinstance(skill_neighbors, int)
                and not isinstance(skill_neighbors, bool)
                and skill_neighbors >= 1
            )
        ):
            raise ValueError(
                f"skill_neighbors must be a positive integer, None or 'multiscale', "
                f"got {skill_neighbors!r}"
            )
        self.behavior_modality = behavior_modality
        self.wording_roles = wording_roles
        self.skill_cut_tolerance = skill_cut_tolerance
        self.min_skill_share = min_skill_share
        self.skill_split_ratio = skill_split_ratio
        self.settle_trials = settle_trials
        self.join_wizard_halves = join_wizard_halves
        self.gesture_split = gesture_split
        self.prompt_min_silhouette = prompt_min_silhouette
        self.min_silent_behavior_share = min_silent_behavior_share
        self.opening_split = opening_split
        self.behavior_cap = behavior_cap
        self.behavior_cap_slack = behavior_cap_slack
        self.opening_alpha = opening_alpha
        self.skill_score = skill_score
        self.skill_neighbors = skill_neighbors
        self.set_distance = set_distance
        self.shared_behaviors = shared_behaviors
        self.opening_weight = opening_weight
        self.skill_graph = skill_graph
        self.behavior_graph = behavior_graph
        self.linkage = linkage
        self.action_cut = action_cut
        self.skill_cut = skill_cut
        self.behavior_cut = behavior_cut
        self.action_threshold = action_threshold
        self.skill_threshold = skill_threshold
        self.behavior_threshold = behavior_threshold
        self.n_skills = n_skills
        self.discriminative = discriminative
        self.min_skill_trials = min_skill_trials
        self.max_behaviors_per_skill = max_behaviors_per_skill

    # ------------------------------------------------------------------ stage 1

    def _stage1_threshold(self, distances: np.ndarray, trials: Sequence[np.ndarray]) -> float:
        if self.action_cut == "threshold":
            assert self.action_threshold is not None  # __init__ refuses the rule without one
            return float(self.action_threshold)
        heights = []
        for idx in trials:
            if len(idx) >= 2:
                heights.append(linkage_tree(distances[np.ix_(idx, idx)], method=self.linkage)[:, 2])
        if not heights:
            return 0.0
        h = np.concatenate(heights)
        if self.action_cut == "otsu":
            # Trials hold two to six actions: one dendrogram each is too small to cut on its
            # own, so one threshold is fitted on the merge heights of all of them.
            return otsu_threshold(h) if len(h) > 1 else float(h[0])
        if self.action_cut == "log_otsu":
            pos = h[h > 0]
            return float(np.exp(otsu_threshold(np.log(pos)))) if len(pos) > 1 else float(h.max())
        raise ValueError(
            f"stage-1 cut must be otsu, log_otsu or threshold, got {self.action_cut!r}"
        )

    def _cluster_behaviors(
        self,
        sub: np.ndarray,
        tau: float,
        max_clusters: int | None = None,
        min_silhouette: float = MIN_SILHOUETTE,
    ) -> np.ndarray:
        if len(sub) < 2:
            return np.zeros(len(sub), dtype=np.int64)
        orig = sub
        if self.behavior_graph == "snn":
            sub = shared_neighbor_distances(sub)
        tree = linkage_tree(sub, method=self.linkage)
        if self.behavior_cut == "stage1":
            return labels_at(tree, len(sub), threshold=tau)
        return choose_cut(
            sub,
            tree,
            score_distances=orig,
            rule=self.behavior_cut,
            threshold=self.behavior_threshold,
            max_clusters=max_clusters or self.max_behaviors_per_skill,
            min_silhouette=min_silhouette,
        )

    def _trial_behavior_count(self, idx: np.ndarray, trial_of_action: np.ndarray) -> int:
        """The most stage-1 behaviors any one trial shows among the actions ``idx``."""
        best = 1
        pos = {int(a): i for t in self.trial_behaviors_ for i, a in enumerate(t.actions)}
        owner = {int(a): k for k, t in enumerate(self.trial_behaviors_) for a in t.actions}
        seen: dict[int, set[int]] = {}
        for a in idx.tolist():
            k = owner[a]
            seen.setdefault(k, set()).add(int(self.trial_behaviors_[k].labels[pos[a]]))
        for labs in seen.values():
            best = max(best, len(labs))
        return best

    def _skill_behaviors(
        self,
        skill: int,
        idx: np.ndarray,
        distances: np.ndarray,
        modality_terms: tuple[np.ndarray, np.ndarray] | None,
        opens: np.ndarray,
        tau: float,
        trial_of_action: np.ndarray,
        rewards: np.ndarray,
    ) -> np.ndarray:
        """Stage 3 for one skill's own (not shared) actions ``idx``: behavior labels 0..m-1.
        ``rewards``: per action (all of them), the reward its button named, ``""`` for none."""
        if len(idx) == 0:
            return np.zeros(0, dtype=np.int64)
        sub = distances[np.ix_(idx, idx)]
        if self.behavior_modality == "opening" and modality_terms is not None:
            sub, w = reweigh_by_opening(
                modality_terms[0][np.ix_(idx, idx)],
                modality_terms[1][np.ix_(idx, idx)],
                opens[idx],
            )
            self.behavior_gesture_weight_[skill] = w
        sd = self.opening_worded_[idx]
        if self.wording_roles and sd.any() and (~sd).any():
            # A skill has one S^D (its instruction, in a few wordings): the S^D-worded actions
            # are one behavior, and the others are clustered apart from them (an S^D and a
            # prompt can be worded alike, "who says moo" and "the cow says moo", and share a
            # gesture), consequences apart from prompts (the reward "here is your song" and
            # the prompt "say i want the song").
            lab = np.zeros(len(idx), dtype=np.int64)
            end = self.closing_worded_[idx]
            first = 1
            consequences = np.flatnonzero(~sd & end)
            # The wizard's reward button names what a consequence gave ("here is your song"
            # and "here is your video" differ by one word): one behavior per reward.
            reward = rewards[idx[consequences]]
            for value in sorted({r for r in reward if r}):
                lab[consequences[reward == value]] = first
                first += 1
            # What is neither (prompts) splits only on strong structure: a wizard escalates
            # and rewords prompts within a trial, and a split of one prompt behavior costs
            # as much as a wrong one.
            for part, bar in (
                (consequences[reward == ""], MIN_SILHOUETTE),
                (np.flatnonzero(~sd & ~end), self.prompt_min_silhouette),
            ):
                if len(part) == 0:
                    continue
                sub_lab = self._rest_behaviors(
                    sub[np.ix_(part, part)], idx[part], tau, trial_of_action, min_silhouette=bar
                )
                lab[part] = first + sub_lab
                first += int(sub_lab.max()) + 1
            return lab
        lab = self._rest_behaviors(sub, idx, tau, trial_of_action)
        if self.opening_split:
            lab = split_by_opening(sub, lab, opens[idx], linkage_method=self.linkage)
        return lab

    def _rest_behaviors(
        self,
        sub: np.ndarray,
        idx: np.ndarray,
        tau: float,
        trial_of_action: np.ndarray,
        *,
        min_silhouette: float = MIN_SILHOUETTE,
    ) -> np.ndarray:
        """Labels of a skill's actions ``idx`` (their D_a ``sub``), by the stage-3 cut; a
        silhouette cut splits them only when its mean silhouette exceeds ``min_silhouette``."""
        if len(idx) < 2:
            return np.zeros(len(idx), dtype=np.int64)
        cap = None
        if self.behavior_cap == "trial":
            cap = min(
                self.max_behaviors_per_skill,
                self._trial_behavior_count(idx, trial_of_action) + self.behavior_cap_slack,
            )
        return self._cluster_behaviors(sub, tau, cap, min_silhouette)

    # ------------------------------------------------------------------ fit

    def fit(
        self,
        distances: np.ndarray,
        trial_of_action: Sequence[int] | np.ndarray,
        *,
        modality_terms: tuple[np.ndarray, np.ndarray] | None = None,
        phrases: Sequence[str | None] | None = None,
        rewards: Sequence[str | None] | None = None,
        prompted: Sequence[bool] | None = None,
        wizards: Sequence[str] | None = None,
        skill_partitions: Sequence[np.ndarray] | None = None,
        trial_skills: np.ndarray | None = None,
    ) -> TwoStageClustering:
        """Cluster actions given their ``(n, n)`` D_a matrix and the trial index (0..K-1) of each.

        ``modality_terms``: D_a's gesture and verbal parts (``alpha * gesture`` and
        ``beta * verbal``, summing to ``distances``), for ``behavior_modality="opening"``.
        ``phrases``: each action's robot phrase (``None``: silent), for ``wording_roles``.
        ``rewards``: per action, the reward the wizard's reward button named for it (``None``:
        none; :func:`~backend.learning.recordings.rewards_of_actions`), for ``wording_roles``:
        a skill's consequences given with the same reward are one behavior.
        ``prompted``: per action, the wizard's prompt button was pressed for it
        (:func:`~backend.learning.recordings.prompted_actions`), for ``wording_roles``: such
        an action is a prompt, never the S^D or a consequence, whatever its words.
        ``wizards``: per trial, the wizard who demonstrated it, for ``join_wizard_halves``.
        ``skill_partitions``: per trial, the skill clusters stages 1-2 found on variants of
        D_a (:meth:`skill_partition`); the skills are the median partition of these and the
        one ``distances`` gives (:func:`median_partition`).
        ``trial_skills``: per trial, its skill decided elsewhere (``-1``: none), e.g.
        :func:`absorb_smallest_clusters` of a fit's own; stage 3 runs on these.
        """
        d = np.asarray(distances, dtype=np.float64)
        trial_of_action = np.asarray(trial_of_action, dtype=np.int64)
        k_trials = int(trial_of_action.max(initial=-1)) + 1
        if wizards is not None and len(wizards) < k_trials:
            raise ValueError(f"wizards holds {len(wizards)} entries, one per trial ({k_trials})")
        reward_of_action = np.array(
            [r or "" for r in rewards] if rewards is not None else [""] * len(d), dtype=object
        )
        n = len(d)
        trials, opens, closes = _trial_layout(trial_of_action, n)

        skill = self._fit_skills(
            d,
            trial_of_action,
            trials,
            opens,
            gesture_part=modality_terms[0] if modality_terms is not None else None,
            wizards=wizards,
        )
        tau = self.same_behavior_threshold_
        self.skill_partition_ = 0
        if skill_partitions:
            # Where D_a's variants disagree on the skills, keep the partition they agree on
            # most (the median partition): one variant's failure is outvoted.
            self.skill_partition_ = median_partition([skill, *skill_partitions])
            skill = np.asarray(
                [skill, *skill_partitions][self.skill_partition_], dtype=np.int64
            ).copy()
        if trial_skills is not None:
            if len(trial_skills) != k_trials:
                raise ValueError(
                    f"trial_skills holds {len(trial_skills)} entries, one per trial ({k_trials})"
                )
            skill = np.asarray(trial_skills, dtype=np.int64).copy()
        # A count the therapist gave names every cluster a skill, however small.
        given = self.skill_cut == "n_clusters"
        skill = _prune_and_relabel(skill, 1 if given else self.min_skill_trials)
        self.trial_skill_ = skill

        # Stage 3: re-cluster each skill's actions into its behaviors.
        skill_of_action = np.full(n, -1, dtype=np.int64)
        for s in range(int(skill.max(initial=-1)) + 1):
            skill_of_action[np.concatenate([trials[k] for k in np.flatnonzero(skill == s)])] = s
        shared = np.zeros(n, dtype=bool)
        if self.shared_behaviors and n > 2:
            spread = cross_skill_spread(d, skill_of_action)
            n_skills = int(skill_of_action.max(initial=-1)) + 1
            k = min(n - 1, max(2, round(np.sqrt(n))))
            # Shared: most neighbours are foreign, and they come from at least half of the
            # other skills (a prompt "say cow" near "say clock" is not shared by all skills).
            spread_wide = foreign_skill_count(d, skill_of_action) >= 0.5 * min(k, n_skills - 1)
            shared = (spread >= 0.5) & spread_wide & (skill_of_action >= 0)
            self.cross_skill_spread_ = spread
        # DTT places each role in a trial: the S^D opens it (and comes back when an error
        # correction re-delivers it), a consequence ends it. A wizard words each behavior from
        # a few variants, so a wording's place in other trials tells an action's role.
        sd_worded = opens.copy()
        end_worded = np.zeros(n, dtype=bool)
        if self.wording_roles and phrases is not None:
            # A trial of one action shows no order: its wording says nothing about roles (a
            # praise alone in a "trial" whose S^D the recogniser dropped is not an S^D).
            sd_worded = worded_like(
                phrases,
                opens & ~closes,
                skill_of_action,
                respell=RESPELL_SIMILARITY,
                other_skills_share=SIBLING_OPENING_SHARE,
            )
            # A consequence ends its trial every time; a prompt only when the trial is given up.
            end_worded = (
                worded_like(phrases, closes, skill_of_action, share=0.5, respell=RESPELL_SIMILARITY)
                & ~sd_worded
            )
            # Shared praise is a consequence: a prompt worded alike across skills ("the
            # answer is sad", "the answer is cow") is not.
            shared &= end_worded
        if self.wording_roles and prompted is not None:
            pressed = np.asarray(prompted, dtype=bool) & ~opens  # a trial never opens with one
            sd_worded &= ~pressed
            end_worded &= ~pressed
            shared &= ~pressed
            if phrases is not None:
                # The button marks the prompts, so an unpressed mid-trial action worded like
                # neither the S^D nor a consequence is what error correction also says
                # there: the S^D again, reworded. Its neighbours tell which.
                spoken = np.array([bool(p) for p in phrases], dtype=bool)
                sd_worded |= redelivered_openings(
                    d,
                    skill_of_action,
                    openings=sd_worded,
                    prompts=pressed,
                    candidates=spoken & ~opens & ~sd_worded & ~end_worded & ~pressed,
                )
        self.opening_worded_ = sd_worded
        self.closing_worded_ = end_worded
        # A trial opens with its S^D, never with a consequence: an S^D is not shared praise
        # even when its words are shared by sibling skills ("do this"). A consequence the
        # reward button named gave that reward: it is the skill's own, one behavior per
        # reward, however near other skills' praise its words sit ("here is your game").
        shared &= ~sd_worded & (reward_of_action == "")
        behavior_of_action = np.full(n, -1, dtype=np.int64)
        self.behavior_gesture_weight_: dict[int, float] = {}
        next_id = 0
        for s in range(int(skill.max(initial=-1)) + 1):
            members = np.flatnonzero(skill_of_action == s)
            # Actions whose neighbours lie mostly in other skills (praise: every skill ends
            # with it, in ever-changing words) form one behavior of the skill.
            own, common = members[~shared[members]], members[shared[members]]
            for idx, lab in (
                (
                    own,
                    self._skill_behaviors(
                        s, own, d, modality_terms, opens, tau, trial_of_action, reward_of_action
                    ),
                ),
                (common, np.zeros(len(common), dtype=np.int64)),
            ):
                if len(idx) == 0:
                    continue
                behavior_of_action[idx] = lab + next_id
                next_id += int(lab.max(initial=-1)) + 1
        if self.min_silent_behavior_share > 0 and phrases is not None:
            behavior_of_action = prune_incidental_behaviors(
                behavior_of_action,
                skill_of_action,
                trial_of_action,
                silent=np.array([not p for p in phrases], dtype=bool),
                min_share=self.min_silent_behavior_share,
            )
        self.skill_of_action_ = skill_of_action
        self.behavior_of_action_ = behavior_of_action
        return self

    def _fit_skills(
        self,
        d: np.ndarray,
        trial_of_action: np.ndarray,
        trials: list[np.ndarray],
        opens: np.ndarray,
        *,
        gesture_part: np.ndarray | None,
        wizards: Sequence[str] | None,
    ) -> np.ndarray:
        """Stages 1-2: each trial's skill cluster (``-1``: no actions), before pruning. Sets
        the stage-1 and D_B attributes."""
        k_trials = len(trials)
        # Stage 1: behaviors per trial.
        tau = self._stage1_threshold(d, trials)
        self.same_behavior_threshold_ = tau
        tb: list[TrialBehaviors] = []
        for idx in trials:
            if len(idx) < 2:
                tb.append(TrialBehaviors(idx, np.zeros(len(idx), dtype=np.int64)))
                continue
            tree = linkage_tree(d[np.ix_(idx, idx)], method=self.linkage)
            tb.append(TrialBehaviors(idx, labels_at(tree, len(idx), threshold=tau)))
        self.trial_behaviors_ = tb

        # D_b between all stage-1 behaviors, then D_B between trials.
        beh = [b for t in tb for b in t.behaviors()]
        owner = np.array([k for k, t in enumerate(tb) for _ in t.behaviors()], dtype=np.int64)
        n_b = len(beh)
        db = behavior_distances(d, beh)
        weights = np.ones(n_b)
        if self.discriminative and n_b and k_trials > 1:
            present = np.zeros((n_b, k_trials), dtype=bool)
            close = db <= tau
            for k in range(k_trials):
                present[:, k] = close[:, owner == k].any(axis=1)
            n_with = np.maximum(present.sum(axis=1), 1)
            weights = np.log(k_trials / n_with)
        if self.opening_weight is not None and n_b:
            # DTT: a trial opens with its S^D, which names the skill; consequences (praise,
            # rewards) are shared by all skills. The behavior holding the trial's first
            # action weighs opening_weight times the others in D_B.
            opening = np.array([bool(opens[b].any()) for b in beh], dtype=bool)
            base = weights if self.discriminative else np.ones(n_b)
            weights = np.where(
                opening, self.opening_weight * np.maximum(base.max(initial=1.0), 1e-9), base
            )
        self.behavior_weights_ = [weights[owner == k] for k in range(k_trials)]
        offsets = np.zeros(k_trials + 1, dtype=np.int64)
        np.cumsum([len(t.behaviors()) for t in tb], out=offsets[1:])
        if self.set_distance == "chamfer":
            dB = chamfer_matrix(db, weights, offsets)
        else:
            dB = np.zeros((k_trials, k_trials))
            weighted = self.discriminative or self.opening_weight is not None
            for a in range(k_trials):
                ra = slice(offsets[a], offsets[a + 1])
                for b in range(a + 1, k_trials):
                    rb = slice(offsets[b], offsets[b + 1])
                    block = db[ra, rb]
                    if block.size == 0:
                        v = (
                            0.0
                            if offsets[a + 1] == offsets[a] and offsets[b + 1] == offsets[b]
                            else np.inf
                        )
                    else:
                        w = (weights[ra], weights[rb]) if weighted else (None, None)
                        v = behavior_set_distance(block, weights_a=w[0], weights_b=w[1])
                    dB[a, b] = dB[b, a] = v
        finite = np.isfinite(dB)
        if not finite.all():
            # A trial without actions is as far as the farthest pair (it will be pruned).
            dB[~finite] = dB[finite].max(initial=1.0) * 2 + 1.0
        self.skill_distances_ = dB

        # Stage 2: skills.
        with_actions = np.array([len(t.actions) > 0 for t in tb], dtype=bool)
        skill = np.full(k_trials, -1, dtype=np.int64)
        live = np.flatnonzero(with_actions)
        self.skill_graph_distances_ = np.full((k_trials, k_trials), np.inf)
        if len(live) == 1:
            skill[live] = 0
        elif len(live) > 1:
            orig = dB[np.ix_(live, live)]
            graph = self.skill_graph != "none"
            knn_weights = np.where(opens, self.opening_weight or 1.0, 1.0)
            if self.skill_graph == "snn":
                sub = skill_graph_distances(orig, n_neighbors=self.skill_neighbors)
            elif self.skill_graph == "action_knn":
                sub = action_neighbor_trial_distances(d, trial_of_action, weights=knn_weights)[
                    np.ix_(live, live)
                ]
            else:
                sub = orig
            tree = linkage_tree(sub, method=self.linkage)
            score_views: dict[str, np.ndarray | list[np.ndarray]] = {
                "distances": orig,
                "graph": sub,
                "both": [orig, sub],
            }
            lab = choose_cut(
                sub,
                tree,
                score_distances=score_views[self.skill_score],
                rule=self.skill_cut,
                threshold=self.skill_threshold,
                n_clusters=self.n_skills,
                max_clusters=max(2, len(live) // 2),
                tolerance_se=self.skill_cut_tolerance,
            )
            if self.skill_cut == "silhouette" and self.skill_split_ratio > 0 and graph:
                # Both graphs' distances are 1 - a normalised affinity.
                views = [1.0 - sub]
                if self.gesture_split and gesture_part is not None:
                    views.append(
                        1.0
                        - action_neighbor_trial_distances(
                            gesture_part, trial_of_action, weights=knn_weights
                        )[np.ix_(live, live)]
                    )
                k = split_separated_merges(
                    tree,
                    views,
                    int(lab.max(initial=-1)) + 1,
                    max_ratio=self.skill_split_ratio,
                )
                lab = labels_at(tree, len(live), n_clusters=k)
            if self.skill_cut == "silhouette" and self.min_skill_share > 0:
                lab = absorb_small_clusters(lab, sub, min_share=self.min_skill_share)
            if self.join_wizard_halves and wizards is not None:
                wiz = np.asarray(wizards, dtype=str)[:k_trials][live]
                lab = join_wizard_halves(lab, [sub, orig], wiz)
                if self.skill_cut == "n_clusters" and self.n_skills is not None:
                    # Joining a skill's wizard halves must not cost the count the therapist
                    # gave: cut finer until the joined clusters number at least that many.
                    k = target = int(self.n_skills)
                    while len(np.unique(lab)) < target and k < len(live):
                        k += 1
                        lab = join_wizard_halves(
                            labels_at(tree, len(live), n_clusters=k), [sub, orig], wiz
                        )
            if self.settle_trials and graph:
                lab = settle_trials(lab, orig, sub)
            skill[live] = lab
            self.skill_graph_distances_[np.ix_(live, live)] = sub
        return skill

    def skill_partition(
        self,
        distances: np.ndarray,
        trial_of_action: Sequence[int] | np.ndarray,
        *,
        gesture_part: np.ndarray | None = None,
        wizards: Sequence[str] | None = None,
    ) -> np.ndarray:
        """Stages 1-2 alone on another D_a of the same actions: per trial its skill cluster
        (``-1``: no actions; not pruned), for :meth:`fit`'s ``skill_partitions``. Leaves the
        fitted attributes alone."""
        d = np.asarray(distances, dtype=np.float64)
        owner = np.asarray(trial_of_action, dtype=np.int64)
        trials, opens, _ = _trial_layout(owner, len(d))
        return copy.copy(self)._fit_skills(
            d, owner, trials, opens, gesture_part=gesture_part, wizards=wizards
        )


def _trial_layout(
    trial_of_action: np.ndarray, n: int
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Each trial's actions, and per action whether it opens or closes its trial (DTT: a
    trial opens with its S^D and ends with its consequence; the levels use both)."""
    k_trials = int(trial_of_action.max(initial=-1)) + 1
    trials = [np.flatnonzero(trial_of_action == k) for k in range(k_trials)]
    opens = np.zeros(n, dtype=bool)
    closes = np.zeros(n, dtype=bool)
    for idx in trials:
        if len(idx):
            opens[int(idx.min())] = True
            closes[int(idx.max())] = True
    return trials, opens, closes


def _prune_and_relabel(labels: np.ndarray, min_size: int) -> np.ndarray:
    """Drop clusters smaller than ``min_size`` (label -1) and renumber the rest by decreasing size."""
    out = np.full_like(labels, -1)
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    order = [
        i
        for c, i in sorted(
            zip(counts.tolist(), ids.tolist(), strict=True), key=lambda p: (-p[0], p[1])
        )
        if c >= min_size
    ]
    for new, old in enumerate(order):
        out[labels == old] = new
    return out
