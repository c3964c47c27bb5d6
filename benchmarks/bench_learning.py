"""Learning benchmark: quality (default vs paper preset), real gestures, DTW speed, scaling.

    python benchmarks/bench_learning.py [--quick] [--sections quality,rest,lost,rates,targets,msr,dtw,speed,scaling]
    python benchmarks/bench_learning.py --sections count   # learning with the count given

Prints one block per section; every figure is measured in this run. Quality uses the spec's
metrics (backend.learning.metrics.score_clustering) on simulated sessions of the paper's
size (4 participants x 4 sessions x 9 trials = 144 trials) for several seeds and two
differently configured simulations (NAO-scale robot motion; a wizard with other wording; two
wizards with mixed wording), plus two held-out datasets (seed 7; seed 11 with two wizards)
that were not looked at while the default preset was first designed, seven fresh ones
(``FRESH``) that no setting was chosen on, and five of other protocols and rigs (4, 6 and 8
skills; 30 / 15 Hz joints; a worse tracker and recogniser: ``VARIED``), and seventeen whose
gestures are real recordings (``RECORDED`` and ``RECORDED_FRESH``: MSR Action3D takes, one
recorded subject per simulated person, mostly several wizards), each group averaged apart.
``rest``: three of them with the wizard's arms settling elsewhere now and then
(``backend.simulation.settle_arms``), learned with the rest followed and with one rest.
``lost``: the same datasets with the wizard's tracking lost for a whole trial per session or
for 3 s stretches (``backend.simulation.lose_tracking``). ``rates``: seed 0's robot stream at
60 and 120 Hz, simulated at that rate and interpolated up (``interpolate_up``). ``targets``:
each child taught only their own six of the twelve skills (``skills_per_participant``), beside
every child every skill, learned whole and with P04 held out (the policy scored on P04).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.demonstrations.bundle import Demonstration
from backend.learning.distance import ActionDistance, dtw_matrix, mirror_arms, warm_up
from backend.learning.embedding import PhraseEmbedder
from backend.learning.evaluation import evaluate
from backend.learning.hac import choose_cut, linkage_tree, shared_neighbor_distances
from backend.learning.metrics import score_clustering
from backend.learning.pipeline import LearningParams, learn_behavior_model
from backend.learning.recordings import trial_recordings
from backend.simulation import (
    SimulationConfig,
    interpolate_up,
    lose_tracking,
    settle_arms,
    simulate_dataset,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clustering_sweep  # its FRESH datasets

MSR = clustering_sweep.MSR  # shared/data beside the checkout


def _trials(demos: list) -> list:
    return [t for d in demos for t in trial_recordings(d)]


def _row(name: str, s: dict, t: float) -> str:
    seg, sk, bh = s["segmentation"], s["skills"], s["behaviors"]
    return (
        f"{name:<34} segF1 {seg['f1']:.3f} R {seg['recall']:.3f} | "
        f"skills acc {sk['accuracy']:.3f} ari {sk['ari']:.3f} "
        f"n={sk['clusters']:>2}/{sk['true_labels']} | behaviors acc {bh['accuracy']:.3f} ari {bh['ari']:.3f} "
        f"n={bh['clusters']:>3}/{bh['true_labels']} | {t:5.1f} s"
    )


FRESH: list[tuple[str, int, SimulationConfig | None]] = [
    (f"fresh: {name}", seed, cfg) for name, (seed, cfg) in clustering_sweep.FRESH.items()
]
"""Datasets no default setting was chosen on (``clustering_sweep.py --datasets fresh``)."""
VARIED: list[tuple[str, int, SimulationConfig | None]] = [
    (f"varied: {name} ({len(cfg.skills) if cfg else 12} skills)", seed, cfg)
    for name, (seed, cfg) in clustering_sweep.VARIED.items()
]
"""Other protocols and rigs (``clustering_sweep.py --datasets varied``)."""
RECORDED: list[tuple[str, int, SimulationConfig | None]] = [
    (f"recorded: {name}", seed, cfg) for name, (seed, cfg) in clustering_sweep.RECORDED.items()
]
"""Real motion (``clustering_sweep.py --datasets recorded``): MSR Action3D takes for the
gestures it has a class for, one recorded subject per simulated person."""
RECORDED_FRESH: list[tuple[str, int, SimulationConfig | None]] = [
    (f"recorded fresh: {name}", seed, cfg)
    for name, (seed, cfg) in clustering_sweep.RECORDED_FRESH.items()
]
"""Real motion, mostly two to four wizards (``--datasets recorded-fresh``)."""


def quality(embedder: PhraseEmbedder, seeds: list[int]) -> None:
    print("== quality: spec metrics, default vs paper preset (144 trials each)")
    configs = [(f"seed {s}", s, None) for s in seeds]
    configs += [
        ("seed 0, NAO-scale robot", 0, SimulationConfig(robot_scale=True)),
        ("seed 0, alternative wording", 0, SimulationConfig(wording="alternative")),
        ("seed 5, 2 wizards, mixed wording", 5, SimulationConfig(wording="mixed", n_wizards=2)),
    ]
    n_main = len(configs)
    # Held out: never looked at while the default preset was designed.
    configs += [
        ("held out: seed 7", 7, None),
        ("held out: seed 11, 2 wizards, mixed", 11, SimulationConfig(wording="mixed", n_wizards=2)),
    ]
    n_held = len(configs)
    # Fresh: first simulated after the last change to the default preset (the two held-out
    # datasets above had been used in clustering sweeps by then), so no setting saw them.
    configs += FRESH
    n_fresh = len(configs)
    configs += VARIED
    n_varied = len(configs)
    configs += RECORDED
    n_recorded = len(configs)
    configs += RECORDED_FRESH
    means: dict[str, list[tuple[float, float, float]]] = {"default": [], "paper": []}
    for name, seed, cfg in configs:
        demos = simulate_dataset(random_state=seed, config=cfg)
        trials = _trials(demos)
        for preset in ("default", "paper"):
            res = learn_behavior_model(
                trials, params=LearningParams(preset=preset), embedder=embedder
            )
            s = score_clustering(demos, res.model)
            means[preset].append(
                (
                    s["segmentation"]["f1"],
                    s["skills"]["accuracy"],
                    s["behaviors"]["accuracy"],
                    s["segmentation"]["recall"],
                )
            )
            print(_row(f"{name} [{preset}]", s, res.timing_s["total"]), flush=True)
    for preset, rows in means.items():
        for label, a in (
            (f"{n_main} datasets", np.array(rows[:n_main])),
            ("2 held-out datasets", np.array(rows[n_main:n_held])),
            (f"{len(FRESH)} fresh datasets", np.array(rows[n_held:n_fresh])),
            (f"{len(VARIED)} varied datasets", np.array(rows[n_fresh:n_varied])),
            (f"{len(RECORDED)} recorded-gesture datasets", np.array(rows[n_varied:n_recorded])),
            (f"{len(RECORDED_FRESH)} fresh recorded-gesture datasets", np.array(rows[n_recorded:])),
        ):
            if not len(a):
                continue
            # Recall caps skill accuracy: a true action no found action matches counts as wrong.
            print(
                f"mean over {label} [{preset}]: segF1 {a[:, 0].mean():.3f} (recall "
                f"{a[:, 3].mean():.3f})  skills acc {a[:, 1].mean():.3f}  behaviors acc "
                f"{a[:, 2].mean():.3f}"
            )


REST_DATASETS = ("0", "rec0", "mixed", "1", "rec3")
"""``clustering_sweep.py`` datasets the moving-rest section perturbs (keyframed, real
gestures, two wizards)."""


def _perturbed_datasets() -> Iterator[tuple[str, list[Demonstration]]]:
    """The :data:`REST_DATASETS` the perturbation sections change, as simulated."""
    for name in REST_DATASETS:
        if name not in clustering_sweep.DATASETS:
            continue  # rec0 needs shared/data beside the checkout
        seed, cfg = clustering_sweep.DATASETS[name]
        yield name, simulate_dataset(random_state=seed, config=cfg)


def _learn_row(
    rows: dict[str, list[tuple[float, float, float]]],
    label: str,
    kind: str,
    demos: list[Demonstration],
    embedder: PhraseEmbedder,
    params: LearningParams | None = None,
) -> None:
    """Learn ``demos``, print their row and keep its figures under ``kind`` for the means."""
    res = learn_behavior_model(_trials(demos), params=params, embedder=embedder)
    s = score_clustering(demos, res.model)
    rows.setdefault(kind, []).append(
        (s["segmentation"]["f1"], s["skills"]["accuracy"], s["behaviors"]["accuracy"])
    )
    print(_row(f"{label}, {kind}", s, res.timing_s["total"]), flush=True)


def _print_means(rows: dict[str, list[tuple[float, float, float]]]) -> None:
    for kind, r in rows.items():
        m = np.mean(r, axis=0)
        print(
            f"mean over {len(r)} datasets, {kind}: segF1 {m[0]:.3f}  skills acc {m[1]:.3f}  "
            f"behaviors acc {m[2]:.3f}"
        )


def moving_rest(embedder: PhraseEmbedder) -> None:
    """The wizard's arms settled elsewhere now and then (``settle_arms``: 3 cm per axis and
    arm at each trial start, or at random moments): learned with the rest followed where it
    moves (``moving_rest``, the default) and with one rest per session."""
    print("== arms settled elsewhere (3 cm sd per axis): moving_rest on / off")
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for name, demos in _perturbed_datasets():
        for at in (None, "trials", "random"):
            moved = (
                demos
                if at is None
                else [settle_arms(d, sd_m=0.03, at=at, random_state=k) for k, d in enumerate(demos)]
            )
            for follow in (True, False) if at else (True,):
                kind = f"{at or 'steady'}, {'followed' if follow else 'one rest'}"
                _learn_row(rows, name, kind, moved, embedder, LearningParams(moving_rest=follow))
    _print_means(rows)


LOST_KINDS: dict[str, dict[str, Any]] = {
    "tracked": {},
    "a whole trial lost per session": {"whole_trials": 1},
    "6 x 3 s lost per session": {"bursts": 6, "burst_s": 3.0},
}
"""How the tracking-loss section loses the wizard (``backend.simulation.lose_tracking``)."""


def tracking_lost(embedder: PhraseEmbedder) -> None:
    """The wizard out of the tracker's view (``lose_tracking``): the robot stream lost for one
    whole trial per session, or for six 3 s stretches. Where a trial is lost whole its
    actions' gestures are unknown (D_a gives them the typical pair's gesture term); inside a
    tracked trial lost frames are interpolated."""
    print("== the wizard's tracking lost: whole trials, or 3 s stretches")
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for name, demos in _perturbed_datasets():
        for kind, loss in LOST_KINDS.items():
            gone = [lose_tracking(d, **loss, random_state=k) for k, d in enumerate(demos)]
            _learn_row(rows, name, kind, gone, embedder)
    _print_means(rows)


TARGET_SEEDS = tuple(range(9))
"""Seeds of the per-child targets section."""


def child_targets(embedder: PhraseEmbedder) -> None:
    """Each child taught only their own targets, as in DTT practice (``simulate_dataset``'s
    ``skills_per_participant=6``: every skill taught to two of the four children) beside every
    child every skill: learned on all 16 sessions, and with P04 held out (the policy scored
    on P04 as ``tlfd evaluate`` does), also with the count of skills given (as a therapist
    may tell the Repair page). Held out, half the skills are then seen with one child only,
    six trials each, and two similar skills are often taught to different children."""
    print("== each child their own targets (6 of 12 skills) / every child every skill")
    rows: dict[str, list[tuple[float, float, float]]] = {}
    policy: dict[str, list[float]] = {}
    for seed in TARGET_SEEDS:
        for kind, per_child in (("every skill a child", None), ("6 skills a child", 6)):
            demos = simulate_dataset(random_state=seed, skills_per_participant=per_child)
            _learn_row(rows, str(seed), kind, demos, embedder)
            train = [d for d in demos if d.session.participant != "P04"]
            test = [d for d in demos if d.session.participant == "P04"]
            taught = len({t["skill"] for d in train for t in d.annotations["trials"]})
            # the count given: what a therapist can tell the Repair page
            for how, params in (("", None), (", count given", LearningParams(n_skills=taught))):
                r = evaluate(train=train, test=test, embedder=embedder, learning_params=params)
                held = f"{kind}, P04 held out{how}"
                rows.setdefault(held, []).append(
                    (r["segmentation"]["f1"], r["skills"]["accuracy"], r["behaviors"]["accuracy"])
                )
                policy.setdefault(held, []).append(r["policy"]["all"]["all"]["accuracy"])
                gestural = r["policy"]["gestural"]["all"]["accuracy"]
                print(
                    f"{seed}, {held}: skills acc {r['skills']['accuracy']:.3f} "
                    f"n={r['skills']['clusters']}/{r['skills']['true_labels']} | behaviors acc "
                    f"{r['behaviors']['accuracy']:.3f} | policy on P04 "
                    f"{policy[held][-1]:.3f} (gestural {gestural:.3f})",
                    flush=True,
                )
    _print_means(rows)
    for kind, v in policy.items():
        print(f"mean over {len(v)} datasets, {kind}: policy {np.mean(v):.3f}")


RATES_HZ = (60.0, 120.0)
"""Robot stream rates the rates section learns at (seed 0, as simulated and interpolated up)."""


def robot_rates(embedder: PhraseEmbedder) -> None:
    """Seed 0 with the wizard's tracker at 60 and 120 Hz: simulated at that rate (white noise
    per frame) and interpolated up from 20 Hz (frames not each measured, as a rig that
    resamples a slower sensor's). Learning reads the robot joints at 20 Hz either way
    (``recordings.ANALYSIS_RATE_HZ``)."""
    print("== robot joints faster than 20 Hz: simulated at the rate / interpolated up")
    base = simulate_dataset(random_state=0)
    cases = [("20 Hz", base)]
    for rate in RATES_HZ:
        cases.append(
            (
                f"{rate:g} Hz simulated",
                simulate_dataset(random_state=0, config=SimulationConfig(rate_hz=rate)),
            )
        )
        cases.append((f"{rate:g} Hz interpolated", [interpolate_up(d, rate_hz=rate) for d in base]))
    for name, demos in cases:
        res = learn_behavior_model(_trials(demos), embedder=embedder)
        print(
            _row(f"seed 0, {name}", score_clustering(demos, res.model), res.timing_s["total"]),
            flush=True,
        )


COUNT_GROUPS = ("main", "fresh", "wizards", "wizards-fresh", "recorded", "recorded-fresh")
"""``clustering_sweep.py``'s groups of 12-skill datasets, learned with and without the count."""


def count_given(embedder: PhraseEmbedder) -> None:
    """Skills and behaviors learned without the count and with the true count of skills given
    (``n_skills``, as a therapist may enter it), per dataset and group; ``skill_count`` says
    whether the data's skills had the count (found), were joined down to it, or it was the
    cut."""
    print("== a count of skills given: without -> with the true count (full learning)")
    scores: dict[str, tuple[list[float], str]] = {}  # skills, behaviors without/with; path
    for group in COUNT_GROUPS:
        rows = []
        for name in clustering_sweep.GROUPS[group]:
            if name not in scores:
                seed, cfg = clustering_sweep.DATASETS[name]
                demos = simulate_dataset(random_state=seed, config=cfg)
                trials = _trials(demos)
                n_true = len({t["skill"] for d in demos for t in d.annotations["trials"]})
                out: list[float] = []
                for params in (LearningParams(), LearningParams(n_skills=n_true)):
                    res = learn_behavior_model(trials, params=params, embedder=embedder)
                    s = score_clustering(demos, res.model)
                    out += [s["skills"]["accuracy"], s["behaviors"]["accuracy"]]
                scores[name] = (out, str(res.model.params["skill_count"]))
                print(
                    f"{group}: {name:<6} skills {out[0]:.3f} -> {out[2]:.3f} | behaviors "
                    f"{out[1]:.3f} -> {out[3]:.3f} | {scores[name][1]}",
                    flush=True,
                )
            rows.append(scores[name][0])
        m = np.array(rows).mean(axis=0)
        print(
            f"mean over {len(rows)} {group} datasets: skills {m[0]:.3f} -> {m[2]:.3f} | "
            f"behaviors {m[1]:.3f} -> {m[3]:.3f}",
            flush=True,
        )


def msr() -> None:
    print("== real gestures: MSR Action3D arm gestures, gesture part of D_a")
    doc = json.loads(MSR.read_text())
    joints = [np.asarray(g["frames"], dtype=np.float64) for g in doc["gestures"]]
    labels = [g["label"] for g in doc["gestures"]]
    from sklearn.metrics import adjusted_rand_score

    # The recordings' one-arm gestures are all right-handed; a left-handed person makes them
    # mirrored. Half the gestures mirrored (a fixed draw) tests D_a's one-arm mirroring.
    rng = np.random.default_rng(0)
    other_arm = [mirror_arms(j) if rng.random() < 0.5 else j for j in joints]
    for name, kw, data in [
        (
            "paper (DTW / min length)",
            {
                "weighting": "constant",
                "term_scale": "median",
                "dtw_normalization": "min",
                "mirror_one_arm": False,
            },
            joints,
        ),
        ("default (DTW / (n+m))", {"weighting": "constant"}, joints),
        (
            "half other arm, unmirrored",
            {"weighting": "constant", "mirror_one_arm": False},
            other_arm,
        ),
        ("half other arm, default", {"weighting": "constant"}, other_arm),
    ]:
        metric = ActionDistance(**kw).fit([(j, None) for j in data])
        t0 = time.perf_counter()
        d = metric.pairwise([(j, None) for j in data])
        el = time.perf_counter() - t0
        nearest = np.where(np.eye(len(d), dtype=bool), np.inf, d).argmin(axis=1)
        nn = np.mean([labels[i] == labels[j] for i, j in enumerate(nearest)])
        plain13 = adjusted_rand_score(
            labels, choose_cut(d, linkage_tree(d), rule="n_clusters", n_clusters=13)
        )
        snn = shared_neighbor_distances(d)
        tree = linkage_tree(snn)
        snn13 = adjusted_rand_score(labels, choose_cut(snn, tree, rule="n_clusters", n_clusters=13))
        sil = choose_cut(snn, tree, rule="silhouette", score_distances=d, max_clusters=60)
        print(
            f"{name:<26} 1-NN label agreement {nn:.3f} | ARI HAC-average k=13 {plain13:.3f} | "
            f"SNN+average k=13 {snn13:.3f} | SNN+silhouette k={len(set(sil))} ARI {adjusted_rand_score(labels, sil):.3f} | {len(d)} gestures, D in {el:.2f} s"
        )


def dtw_speed(embedder: PhraseEmbedder) -> None:
    print("== DTW: this kernel vs dtaidistance C distance_matrix_fast, same pairs, one run")
    import tslearn.metrics
    from dtaidistance import dtw_ndim

    demos = simulate_dataset(random_state=0)
    res = learn_behavior_model(_trials(demos), embedder=embedder)
    segs = [np.ascontiguousarray(a.joints) for a in res.model.actions if len(a.joints)]
    n = len(segs)
    reps = {"ours": [], "dtaidistance": []}
    for _ in range(3):
        t0 = time.perf_counter()
        ours = dtw_matrix(segs)
        reps["ours"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref = dtw_ndim.distance_matrix_fast(segs, ndim=12, parallel=True)
        reps["dtaidistance"].append(time.perf_counter() - t0)
    iu = np.triu_indices(n, k=1)
    t_ours, t_dtai = min(reps["ours"]), min(reps["dtaidistance"])
    print(
        f"{n} action segments, {len(iu[0])} pairs, mean length {np.mean([len(s) for s in segs]):.0f} frames"
    )
    print(
        f"ours {t_ours:.3f} s | dtaidistance {t_dtai:.3f} s | ratio ours/dtai {t_ours / t_dtai:.2f} (best of 3)"
    )
    print(f"max |ours - dtaidistance| = {np.abs(ours[iu] - ref[iu]).max():.2e}")
    sub = segs[:60]
    t0 = time.perf_counter()
    ts = tslearn.metrics.cdist_dtw(sub)
    t_ts = time.perf_counter() - t0
    t0 = time.perf_counter()
    mine = dtw_matrix(sub)
    t_m = time.perf_counter() - t0
    print(
        f"tslearn cdist_dtw on 60 segments {t_ts:.3f} s vs ours {t_m:.3f} s ({t_ts / t_m:.0f}x); max diff {np.abs(ts - mine).max():.2e}"
    )
    # Live policy: one query against a few hundred table entries.
    metric = res.distance
    table = metric.prepare([a.joints for a in res.model.actions[:300]], [None] * 300)
    q = (res.model.actions[0].joints, None)
    metric.one_to_many(q, table)
    times = []
    for _ in range(50):
        t0 = time.perf_counter()
        metric.one_to_many(q, table)
        times.append(time.perf_counter() - t0)
    print(
        f"one_to_many vs 300 entries: p50 {1000 * np.median(times):.2f} ms, p90 {1000 * np.percentile(times, 90):.2f} ms"
    )


def speed(embedder: PhraseEmbedder) -> None:
    print("== learning time, 144 trials, warm (process, numba and model already loaded)")
    trials = _trials(simulate_dataset(random_state=0))
    learn_behavior_model(trials, embedder=embedder)  # warm: numba kernels, embedding cache
    runs = []
    for _ in range(3):
        res = learn_behavior_model(trials, embedder=embedder)
        runs.append(res.timing_s)
    best = min(runs, key=lambda r: r["total"])
    print("best of 3: " + ", ".join(f"{k} {v:.2f} s" for k, v in best.items()))
    cold = learn_behavior_model(trials, embedder=PhraseEmbedder())  # fresh phrase cache
    print("fresh phrase cache: " + ", ".join(f"{k} {v:.2f} s" for k, v in cold.timing_s.items()))


def scaling(embedder: PhraseEmbedder, factors: list[int]) -> None:
    print(
        "== scaling with data size (default preset; time from an untraced run, memory from a traced one; ratios to 1x)"
    )
    base_t = base_m = None
    for f in factors:
        demos = simulate_dataset(n_participants=4 * f, random_state=0)
        trials = _trials(demos)
        learn_behavior_model(trials[:9], embedder=embedder)
        # Time and memory from two runs: tracemalloc slows allocation-heavy Python (the
        # clustering stage ran 4x slower under it), so the timed run is untraced.
        res = learn_behavior_model(trials, embedder=embedder)
        tracemalloc.start()
        learn_behavior_model(trials, embedder=embedder)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        t = res.timing_s["total"]
        base_t, base_m = base_t or t, base_m or peak
        stages = ", ".join(f"{k} {v:.2f}" for k, v in res.timing_s.items() if k != "total")
        print(
            f"{f:>2}x: {len(trials):>5} trials {len(res.model.actions):>5} actions | total {t:7.2f} s ({t / base_t:5.1f}x) | "
            f"peak traced memory {peak / 2**20:7.1f} MiB ({peak / base_m:5.1f}x) | {stages}",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="one seed, scaling up to 4x")
    ap.add_argument("--sections", default="quality,rest,lost,rates,targets,msr,dtw,speed,scaling")
    args = ap.parse_args()
    sections = set(args.sections.split(","))
    t0 = time.perf_counter()
    warm_up()
    embedder = PhraseEmbedder()
    embedder.embed(["warm up"])
    print(f"start-up (numba kernels + embedding model): {time.perf_counter() - t0:.2f} s")
    if "quality" in sections:
        quality(embedder, [0] if args.quick else [0, 1, 2, 3])
    if "msr" in sections:
        msr()
    if "dtw" in sections:
        dtw_speed(embedder)
    if "speed" in sections:
        speed(embedder)
    if "scaling" in sections:
        scaling(embedder, [1, 2, 4] if args.quick else [1, 2, 4, 10])
    if "rest" in sections:
        moving_rest(embedder)
    if "lost" in sections:
        tracking_lost(embedder)
    if "rates" in sections:
        robot_rates(embedder)
    if "targets" in sections:
        child_targets(embedder)
    if "count" in sections:  # not in the default sections: about 5 minutes more
        count_given(embedder)


if __name__ == "__main__":
    main()
