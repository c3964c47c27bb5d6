"""Score clustering parameters in seconds: D_a is computed once per dataset and cached.

Segmentation, embedding and DTW take most of a learning run; the two-stage clustering on a
144-trial dataset takes a fraction of a second. This script learns each simulated dataset
once with the default preset, stores D_a, its gesture and verbal parts, the trial of each
action and the matched annotation of each action (``.cache/clustering-sweep/``), then re-fits
only :class:`~backend.learning.clustering.TwoStageClustering` with the given overrides and
prints the spec's skill and behavior accuracy per dataset (the same scores as
``bench_learning.py``, which remains the benchmark of record). A cached dataset is built
again when the learning, simulation or bundle code has changed since (:func:`code_stamp`):
to compare against the committed code, run it once there.

    python benchmarks/clustering_sweep.py                              # the defaults
    python benchmarks/clustering_sweep.py --set skill_cut=n_clusters n_skills=12
    python benchmarks/clustering_sweep.py --oracle-skills              # stage 3 alone
    python benchmarks/clustering_sweep.py --datasets 0,alt --rebuild
    python benchmarks/clustering_sweep.py --datasets folds            # bench_policy's training sets
    python benchmarks/clustering_sweep.py --datasets wizards          # several wizards

``--oracle-skills`` gives stage 3 the annotated skill of every trial, so behavior accuracy
measures the within-skill clustering alone. Only clustering parameters may be overridden:
the others change D_a, which the cache holds fixed.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import inspect
import json
import os
import sys
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.learning import clustering as clustering_module
from backend.learning.clustering import TwoStageClustering
from backend.learning.metrics import clustering_accuracy, match_model_actions
from backend.learning.pipeline import LearningParams, learn_behavior_model
from backend.learning.recordings import trial_recordings
from backend.simulation import SimulationConfig, simulate_dataset

ROOT = Path(__file__).resolve().parents[1]
DATASETS: dict[str, tuple[int, SimulationConfig | None]] = {
    "0": (0, None),
    "1": (1, None),
    "2": (2, None),
    "3": (3, None),
    "nao": (0, SimulationConfig(robot_scale=True)),
    "alt": (0, SimulationConfig(wording="alternative")),
    "mixed": (5, SimulationConfig(wording="mixed", n_wizards=2)),
    "h7": (7, None),
    "h11": (11, SimulationConfig(wording="mixed", n_wizards=2)),
}
"""The datasets of ``bench_learning.py``'s quality section (h7, h11: its held-out pair)."""
FRESH: dict[str, tuple[int, SimulationConfig | None]] = {
    "s4": (4, None),
    "s5": (5, None),
    "s6": (6, None),
    "s8": (8, None),
    "m9": (9, SimulationConfig(wording="mixed", n_wizards=2)),
    "a13": (13, SimulationConfig(wording="alternative")),
    "n14": (14, SimulationConfig(robot_scale=True)),
}
"""``bench_learning.FRESH``: no default setting was chosen on these; check an idea here last
(``--datasets fresh``), after it has won on the others."""
_K6 = (
    "emotion_sad", "emotion_angry", "imitation_touch_head",
    "imitation_wave", "instruction_wave", "wh_time",
)  # fmt: skip
_K8 = (
    "emotion_sad", "emotion_happy", "emotion_angry", "manding",
    "imitation_raise_arms", "instruction_touch_head", "wh_plane", "wh_cow",
)  # fmt: skip
VARIED: dict[str, tuple[int, SimulationConfig | None]] = {
    "k4": (20, SimulationConfig(skills=("emotion_happy", "manding", "imitation_wave", "wh_cow"))),
    "k6": (21, SimulationConfig(skills=_K6)),  # both hard pairs, 24 trials a skill
    "k8a": (22, SimulationConfig(skills=_K8, wording="alternative")),
    "r30": (23, SimulationConfig(rate_hz=30.0, child_rate_hz=15.0)),  # other tracker rates
    "noisy": (
        24,
        SimulationConfig(
            tracker_jitter_m=0.015,
            dropout_rate=0.08,
            swaps_per_min=1.5,
            outliers_per_min=6.0,
            stt_error_rate=0.2,
        ),
    ),  # a worse tracker and recogniser
}
"""Other protocols and rigs than every other dataset has: 4, 6 or 8 skills instead of 12
(so more trials each; a check that the cut criteria are not fitted to the count 12), joints
at 30 / 15 Hz instead of 20, and a worse tracker and speech recogniser."""
WIZARDS: dict[str, tuple[int, SimulationConfig | None]] = {
    **{f"w{s}": (s, SimulationConfig(wording="mixed", n_wizards=2)) for s in range(30, 36)},
    "w3a": (36, SimulationConfig(wording="mixed", n_wizards=3)),
    "w3b": (37, SimulationConfig(wording="mixed", n_wizards=3)),
    "w2s": (38, SimulationConfig(n_wizards=2)),
    "w2t": (39, SimulationConfig(n_wizards=2)),
}
"""Several wizards, each teaching in their own wording and gestures (W1, W2, ... take the
participants in turn). With ``mixed``, ``mixed`` and ``h11``: the 13 datasets
``join_wizard_halves`` was chosen on (``--datasets wizards``)."""
WIZARDS_FRESH: dict[str, tuple[int, SimulationConfig | None]] = {
    "v50": (50, SimulationConfig(wording="mixed", n_wizards=2)),
    "v51": (51, SimulationConfig(wording="mixed", n_wizards=2)),
    "v52": (52, SimulationConfig(n_wizards=2)),
    "v53": (53, SimulationConfig(n_wizards=2)),
    "v54": (54, SimulationConfig(wording="mixed", n_wizards=3)),
    "v55": (55, SimulationConfig(n_wizards=4)),
    "v56": (56, SimulationConfig(wording="alternative", n_wizards=2)),
    "v57": (57, SimulationConfig(wording="mixed", n_wizards=2, robot_scale=True)),
}
"""Multi-wizard datasets no setting was chosen on (``--datasets wizards-fresh``): like
``fresh``, check an idea here last."""
MSR = ROOT.parent / "shared" / "data" / "msr-action3d-arm-gestures.json"
_RECORDED_CONFIGS: dict[str, tuple[int, dict[str, Any]]] = {
    "rec0": (0, {}),
    "rec3": (3, {}),
    "rec5": (5, {}),
    "rec40": (40, {}),
    "rec41": (41, {"n_wizards": 2, "wording": "mixed"}),
    "rec42": (42, {"n_wizards": 2}),
    "rec43": (43, {"n_wizards": 3, "wording": "mixed"}),
    "rec44": (44, {"n_wizards": 2, "wording": "alternative"}),
    "rec47": (47, {"n_wizards": 2, "wording": "mixed", "robot_scale": True}),
}
_RECORDED_FRESH_CONFIGS: dict[str, tuple[int, dict[str, Any]]] = {
    "rf60": (60, {"n_wizards": 2}),
    "rf61": (61, {"n_wizards": 2, "wording": "mixed"}),
    "rf62": (62, {"n_wizards": 3}),
    "rf63": (63, {"n_wizards": 4, "wording": "mixed"}),
    "rf64": (64, {}),
    "rf65": (65, {"n_wizards": 2, "wording": "alternative"}),
    "rf66": (66, {"n_wizards": 2, "wording": "mixed", "robot_scale": True}),
    "rf67": (67, {"n_wizards": 3, "wording": "mixed"}),
}


def _recorded(
    configs: dict[str, tuple[int, dict[str, Any]]],
) -> dict[str, tuple[int, SimulationConfig | None]]:
    if not MSR.exists():
        return {}
    return {
        name: (seed, SimulationConfig(recorded_gestures=str(MSR), **kw))
        for name, (seed, kw) in configs.items()
    }


RECORDED = _recorded(_RECORDED_CONFIGS)
"""Real motion (``--datasets recorded``): the gestures MSR Action3D has a class for are its
recordings, each simulated person moving as one recorded subject
(``backend.simulation.recorded``). Made in the fifteenth session, when two rules were chosen
looking at them (incidental motion, joining wizards' parts of a skill)."""
RECORDED_FRESH = _recorded(_RECORDED_FRESH_CONFIGS)
"""More real-motion datasets, mostly of two to four wizards (``--datasets recorded-fresh``),
each moving as their own subject: scored for the wizard-join rule's three versions and not
otherwise looked at."""
DATASETS |= FRESH | VARIED
FOLDS: dict[str, tuple[int, str]] = {
    f"f{seed}{held}": (seed, held) for seed in range(6) for held in ("P01", "P02", "P03", "P04")
}
"""The training sets of ``bench_policy.py``'s Table I (its ``simulate(random_state=seed)``
without participant ``held``): 108 trials, nine a skill, where a skill cut errs more."""
GROUPS = {
    "main": [n for n in DATASETS if n not in FRESH and n not in VARIED],
    "fresh": list(FRESH),
    "varied": list(VARIED),
    "folds": list(FOLDS),
    "all": list(DATASETS),
    "wizards": ["m9", "mixed", "h11", *WIZARDS],
    "wizards-fresh": list(WIZARDS_FRESH),
    "recorded": list(RECORDED),
    "recorded-fresh": list(RECORDED_FRESH),
}
DATASETS |= WIZARDS | WIZARDS_FRESH | RECORDED | RECORDED_FRESH  # not in "all" (the 21 above)

CLUSTERING_FIELDS = frozenset(inspect.signature(TwoStageClustering).parameters) & frozenset(
    f.name for f in dataclasses.fields(LearningParams)
) | {"skill_views"}
"""The learning parameters that reach only the clustering (the others change D_a).
``skill_views=false`` drops the cached skill partitions of D_a's variants, which stay as the
default settings found them whatever else is set."""


def parse_overrides(items: Sequence[str]) -> dict:
    """``key=value`` pairs (values parsed as JSON, else kept as text); clustering keys only."""
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected key=value")
        if key not in CLUSTERING_FIELDS:
            raise SystemExit(
                f"--set {key}: not a clustering parameter (D_a is cached; known: "
                f"{', '.join(sorted(CLUSTERING_FIELDS))})"
            )
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def code_stamp() -> str:
    """A hash of the code a cached dataset comes from (learning, simulation, bundle reading):
    a cache built by other code is rebuilt, so ideas are never scored against stale D_a."""
    h = hashlib.sha256()
    for package in ("learning", "simulation", "demonstrations"):
        for path in sorted((ROOT / "backend" / package).glob("*.py")):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def build(name: str, cache: Path) -> Path:
    """Learn dataset ``name`` once with the default preset and store what clustering needs."""
    if name in FOLDS:
        from bench_policy import simulate

        seed, held = FOLDS[name]
        demos = [d for d in simulate(random_state=seed) if d.session.participant != held]
    else:
        seed, config = DATASETS[name]
        demos = simulate_dataset(random_state=seed, config=config)
    trials = [t for d in demos for t in trial_recordings(d)]
    result = learn_behavior_model(trials, params=LearningParams())
    assert result.distance_parts is not None and result.trial_of_action is not None
    matching = match_model_actions(demos, result.model)
    # Per learned action, the annotated skill and behavior it matches ("" when none).
    skill_of = [""] * len(result.model.actions)
    behavior_of = [""] * len(result.model.actions)
    for true, found in zip(matching.true, matching.found_of_true.tolist(), strict=True):
        if found >= 0:
            skill_of[found], behavior_of[found] = true.skill, true.behavior
    path = cache / f"{name}.npz"
    np.savez_compressed(
        path,
        code_stamp=np.array(code_stamp()),
        distances=result.distances,
        gesture_part=result.distance_parts[0],
        verbal_part=result.distance_parts[1],
        trial_of_action=result.trial_of_action,
        found_of_true=matching.found_of_true,
        true_skill=np.array([t.skill for t in matching.true]),
        true_label=np.array([t.label for t in matching.true]),
        action_skill=np.array(skill_of),
        action_behavior=np.array(behavior_of),
        phrase=np.array([a.phrase or "" for a in result.model.actions]),
        reward=np.array([r or "" for r in result.rewards or []]),
        prompted=np.array(result.prompted or [], dtype=bool),
        wizard=np.array(result.wizards or []),
        skill_partitions=np.array(result.skill_partitions or [], dtype=np.int64).reshape(
            len(result.skill_partitions or []), len(result.model.trial_skill)
        ),
    )
    return path


def trial_skills(data: dict) -> np.ndarray:
    """Per trial, the annotated skill most of its matched actions carry (ids by name)."""
    owner = data["trial_of_action"]
    names = sorted({s for s in data["action_skill"].tolist() if s})
    out = np.zeros(int(owner.max(initial=-1)) + 1, dtype=np.int64)
    for k in range(len(out)):
        votes = Counter(s for s in data["action_skill"][owner == k].tolist() if s)
        out[k] = names.index(votes.most_common(1)[0][0]) if votes else 0
    return out


def score(data: dict, overrides: dict, *, oracle_skills: bool) -> tuple[float, float, int, int]:
    """Skill and behavior accuracy (spec definitions) and cluster counts for one dataset."""
    params = LearningParams(**overrides)
    clus = params.clustering()
    # As learn_behavior_model: the variants' partitions only where the cut is found from data.
    views = params.skill_views and params.skill_cut not in ("n_clusters", "threshold")
    parts = (data["gesture_part"], data["verbal_part"])
    fit_data = {
        "modality_terms": parts,
        "phrases": [p or None for p in data["phrase"].tolist()],
        "rewards": [r or None for r in data["reward"].tolist()] if "reward" in data else None,
        "prompted": data["prompted"].tolist() if "prompted" in data else None,
        "wizards": data["wizard"].tolist() if "wizard" in data else None,
        # The skills found on D_a's variants are cached as found with the default settings.
        "skill_partitions": list(data["skill_partitions"])
        if "skill_partitions" in data and views
        else None,
    }
    if oracle_skills:
        truth = trial_skills(data)
        keep = clustering_module._prune_and_relabel
        clustering_module._prune_and_relabel = lambda labels, min_size: truth.copy()
        try:
            clus.fit(data["distances"], data["trial_of_action"], **fit_data)
        finally:
            clustering_module._prune_and_relabel = keep
    else:
        clus.fit(data["distances"], data["trial_of_action"], **fit_data)
    found = data["found_of_true"]
    matched = found >= 0
    skills = np.where(matched, clus.skill_of_action_[np.maximum(found, 0)], -1)
    behaviors = np.where(matched, clus.behavior_of_action_[np.maximum(found, 0)], -1)
    n_skills = len({int(s) for s in clus.trial_skill_ if s >= 0})
    n_behaviors = len({int(b) for b in clus.behavior_of_action_ if b >= 0})
    return (
        clustering_accuracy(data["true_skill"].tolist(), skills),
        clustering_accuracy(data["true_label"].tolist(), behaviors),
        n_skills,
        n_behaviors,
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--datasets",
        default="main",
        help="comma-separated names, or a group: main (the 9 of bench_learning), fresh, varied, "
        "all (those 21), folds (bench_policy's 24 training sets), wizards, wizards-fresh "
        "(several wizards)",
    )
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides")
    ap.add_argument("--oracle-skills", action="store_true", help="annotated skills for stage 3")
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache" / "clustering-sweep")
    ap.add_argument(
        "--rebuild",
        action="store_true",
        help="recompute the cached D_a (done anyway when the "
        "learning, simulation or bundle code changed since it was cached)",
    )
    args = ap.parse_args(argv)
    overrides = parse_overrides(args.overrides)
    names = [m for n in args.datasets.split(",") if n for m in GROUPS.get(n, [n])]
    unknown = [n for n in names if n not in DATASETS and n not in FOLDS]
    if unknown:
        raise SystemExit(
            f"unknown datasets {unknown}; known: {', '.join(DATASETS)}, f0P01 .. f5P04"
        )
    args.cache.mkdir(parents=True, exist_ok=True)
    rows = []
    stamp = code_stamp()
    print(f"overrides {overrides or '{}'}{' (oracle skills)' if args.oracle_skills else ''}")
    for name in names:
        path = args.cache / f"{name}.npz"
        stale = False
        if path.exists() and not args.rebuild:
            with np.load(path) as npz:
                stale = "code_stamp" not in npz.files or str(npz["code_stamp"]) != stamp
        if args.rebuild or stale or not path.exists():
            t0 = time.perf_counter()
            build(name, args.cache)
            why = " (built by other code)" if stale else ""
            print(f"  cached {name}{why} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        with np.load(path) as npz:
            data = {k: npz[k] for k in npz.files}
        t0 = time.perf_counter()
        skill_acc, behavior_acc, n_s, n_b = score(data, overrides, oracle_skills=args.oracle_skills)
        rows.append((skill_acc, behavior_acc))
        print(
            f"  {name:<6} skills {skill_acc:.3f} (n={n_s:>2}) behaviors {behavior_acc:.3f} "
            f"(n={n_b:>2}) clustering {time.perf_counter() - t0:.2f} s"
        )
    mean = np.mean(rows, axis=0)
    print(f"  mean   skills {mean[0]:.3f}        behaviors {mean[1]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
