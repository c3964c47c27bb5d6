"""Policy figures: Table I (paper vs default preset, unrepaired vs repaired), an unseen
wording, the learning curve, and suggestion latency.

Held-out participants: train on three simulated participants, test on the fourth, rotate
(4 folds), pool the decisions. "Unrepaired" is the model the pipeline learns from the training
bundles; "skills given" the same learning told how many target skills were taught (as a
therapist may say on the Repair page; the count of annotated skills); "repaired" is the
annotated model (perfect segmentation and clusters, what a complete cluster repair gives).
Both presets are scored on the same learned model per fold. On simulated data, the default
preset's decisions on the child's answers are also broken down by what the simulated
child really did (a right answer, a wrong gesture, a refusal in words, no answer while
fidgeting or sitting still): which responses the policy misreads.

    python benchmarks/bench_policy.py                 # everything (2.5-10 min on 2 cores)
    python benchmarks/bench_policy.py --quick         # 2 folds, short curve
    python benchmarks/bench_policy.py --data DIR      # bundles from DIR instead of simulating
    python benchmarks/bench_policy.py --seed 5        # another simulated dataset
    python benchmarks/bench_policy.py --wizards 2     # two wizards, each in their own style
    python benchmarks/bench_policy.py --recorded-gestures  # real (MSR Action3D) gestures
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.demonstrations.bundle import Demonstration, read_bundle
from backend.learning.embedding import PhraseEmbedder
from backend.learning.evaluation import (
    _trial_of,
    annotated_model,
    evaluate,
    format_tables_side_by_side,
)
from backend.learning.executed import action_from_span
from backend.learning.metrics import true_actions
from backend.learning.policy import KNNPolicy, PolicyParams
from backend.learning.recordings import trial_recordings
from backend.learning.states import PolicyState, child_state_from_trial, state_window_s
from backend.simulation import TrueResponse

MSR = Path(__file__).resolve().parents[2] / "shared" / "data" / "msr-action3d-arm-gestures.json"
PRESETS = ("paper", "default")
KINDS = ("all", "gestural", "verbal")
CELLS = ("all", "certain", "uncertain")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def pool(records: Sequence[dict]) -> dict:
    """A result-like dict with the policy block computed from pooled decision records."""
    out: dict[str, Any] = {}
    for kind in KINDS:
        out[kind] = {}
        for c in CELLS:
            sel = [
                r["correct"]
                for r in records
                if (kind == "all" or r["response"] == kind)
                and (c == "all" or (c == "certain") == bool(r["certain"]))
            ]
            out[kind][c] = {"accuracy": float(np.mean(sel)) if sel else None, "n": len(sel)}
    return {"policy": out}


def summary(pooled: dict) -> str:
    p = pooled["policy"]

    def acc(k: str, c: str) -> str:
        a = p[k][c]["accuracy"]
        return "  -  " if a is None else f"{a:.3f}"

    cert, unc = p["all"]["certain"], p["all"]["uncertain"]
    gap = (cert["accuracy"] - unc["accuracy"]) * 100 if cert["n"] and unc["n"] else float("nan")
    share = cert["n"] / max(p["all"]["all"]["n"], 1)
    return (
        f"overall {acc('all', 'all')}  gestural {acc('gestural', 'all')}  verbal {acc('verbal', 'all')}  "
        f"certain-uncertain {gap:+.1f} pts  certain share {share:.2f}  (n={p['all']['all']['n']})"
    )


def simulate(
    wording: str = "standard",
    random_state: int = 0,
    n_wizards: int = 1,
    recorded_gestures: Path | None = None,
    true_responses: list[TrueResponse] | None = None,
) -> list[Demonstration]:
    from backend.simulation import SimulationConfig, simulate_dataset

    return simulate_dataset(
        true_responses=true_responses,
        n_participants=4,
        n_sessions=4,
        n_trials=9,
        random_state=random_state,
        config=SimulationConfig(
            wording=wording,
            n_wizards=n_wizards,
            recorded_gestures=str(recorded_gestures) if recorded_gestures else None,
        ),
    )


def table_one(
    demos: Sequence[Demonstration],
    embedder: PhraseEmbedder,
    folds: Sequence[str],
    alt: Sequence[Demonstration] | None,
) -> dict:
    from backend.learning.pipeline import LearningParams, learn_behavior_model

    records: dict[str, list[dict]] = {}
    clustering: list[dict] = []
    learn_s: list[float] = []
    for held in folds:
        train = [d for d in demos if d.session.participant != held]
        test = [d for d in demos if d.session.participant == held]
        trials = [t for d in train for t in trial_recordings(d)]
        t0 = time.perf_counter()
        learned = learn_behavior_model(trials, embedder=embedder)
        learn_s.append(time.perf_counter() - t0)
        # What a therapist who enters how many target skills were taught gets (Repair page).
        n_taught = len({t["skill"] for d in train for t in (d.annotations or {}).get("trials", [])})
        counted = learn_behavior_model(
            trials, params=LearningParams(n_skills=n_taught), embedder=embedder
        )
        oracle = annotated_model(train)
        conditions = {
            "unrepaired": (learned.model, learned.distance),
            "skills given": (counted.model, counted.distance),
            "repaired": (oracle, None),
        }
        for cond, (model, distance) in conditions.items():
            for preset in PRESETS:
                for name, tests in (("held-out", test), ("unseen wording", alt_of(alt, held))):
                    if not tests:
                        continue
                    key = f"{cond}/{preset}/{name}"
                    sink = records.setdefault(key, [])
                    r = evaluate(
                        train=train,
                        test=tests,
                        model=model,
                        distance=distance,
                        embedder=embedder,
                        policy_params=PolicyParams(preset=preset),
                        decisions=sink.append,
                    )
                    if cond == "unrepaired" and preset == "default" and name == "held-out":
                        clustering.append(
                            {k: r[k] for k in ("segmentation", "skills", "behaviors")}
                            | {"calibration": r["calibration"]}
                        )
                    log(f"fold {held} {key}: {summary(pool(sink[-len(sink) :]))}")
    return {"records": records, "clustering": clustering, "learn_s": learn_s}


ANSWER_CLASSES = {
    "gestural": ("right", "wrong gesture", "refusal in words", "none, fidgeting", "none, still"),
    "verbal": ("right", "wrong words", "none"),
}
"""How the simulated child answered, per kind of skill (:func:`answer_class`)."""


def answer_class(kind: str, truth: TrueResponse) -> str:
    """The :data:`ANSWER_CLASSES` entry of a true response to a skill answered by ``kind``."""
    if truth.outcome == "correct":
        return "right"
    if kind == "verbal":
        return "wrong words" if truth.outcome == "incorrect" else "none"
    if truth.outcome == "incorrect":
        return "refusal in words" if truth.answer == "words" else "wrong gesture"
    return "none, fidgeting" if truth.answer == "fidget" else "none, still"


def by_answer(records: Sequence[dict], truths: Sequence[TrueResponse]) -> dict[str, dict]:
    """Decisions on the child's answer to an S^D or a prompt, by what the child really did:
    ``{kind: {class: {"n", "right"}}}``. A decision is matched to the answer to the action
    its state follows (the decisions after an error correction's S^D, which the prompt
    follows whatever the child does, and after a consequence are left out)."""
    answered = {(t.session_id, t.trial_index, t.behavior_start_s): t for t in truths}
    out: dict[str, dict] = {
        k: {c: {"n": 0, "right": 0} for c in cs} for k, cs in ANSWER_CLASSES.items()
    }
    for r in records:
        truth = answered.get((r["session"], r["trial"], r["window_s"][0]))
        if truth is None or r["response"] not in out:
            continue
        cell = out[r["response"]][answer_class(r["response"], truth)]
        cell["n"] += 1
        cell["right"] += int(r["correct"])
    return out


def format_by_answer(cols: dict[str, dict[str, dict]]) -> str:
    names = list(cols)
    lines = [f"{'':<28}" + "".join(f"{n:<22}" for n in names)]
    for kind, classes in ANSWER_CLASSES.items():
        for c in classes:
            cells = [cols[n][kind][c] for n in names]
            if not any(x["n"] for x in cells):
                continue
            texts = [
                f"{x['right']}/{x['n']} ({x['right'] / x['n']:.2f})" if x["n"] else "-"
                for x in cells
            ]
            lines.append(f"{kind + ': ' + c:<28}" + "".join(f"{t:<22}" for t in texts))
    return "\n".join(lines)


def alt_of(alt: Sequence[Demonstration] | None, held: str) -> list[Demonstration]:
    return [d for d in (alt or []) if d.session.participant == held]


def learning_curve(
    demos: Sequence[Demonstration],
    embedder: PhraseEmbedder,
    folds: Sequence[str],
    sizes: Sequence[int],
) -> dict:
    from backend.learning.pipeline import LearningParams, learn_behavior_model

    out: dict[str, dict[int, list[dict]]] = {"unrepaired": {}, "count given": {}, "repaired": {}}
    for held in folds:
        pool_train = [d for d in demos if d.session.participant != held]
        # Round-robin over participants so that n sessions span as many people as possible.
        by_part: dict[str, list[Demonstration]] = {}
        for d in pool_train:
            by_part.setdefault(d.session.participant, []).append(d)
        order = [d for group in zip(*by_part.values(), strict=False) for d in group]
        test = [d for d in demos if d.session.participant == held]
        for n in sizes:
            train = order[:n]
            if len(train) < n:
                continue
            trials = [t for d in train for t in trial_recordings(d)]
            learned = learn_behavior_model(trials, embedder=embedder)
            # What a therapist who enters how many skills they taught gets (tlfd learn --set
            # n_skills=N): with one session, where no skill was taught twice, the only way.
            taught = {t["skill"] for d in train for t in (d.annotations or {}).get("trials", [])}
            counted = learn_behavior_model(
                trials, params=LearningParams(n_skills=len(taught)), embedder=embedder
            )
            for cond, model, distance in (
                ("unrepaired", learned.model, learned.distance),
                ("count given", counted.model, counted.distance),
                ("repaired", annotated_model(train), None),
            ):
                sink = out[cond].setdefault(n, [])
                evaluate(
                    train=train,
                    test=test,
                    model=model,
                    distance=distance,
                    embedder=embedder,
                    decisions=sink.append,
                )
            log(
                f"curve fold {held} n={n}: unrepaired {summary(pool(out['unrepaired'][n]))}; "
                f"count given {summary(pool(out['count given'][n]))}"
            )
    return out


def latency(
    demos: Sequence[Demonstration], embedder: PhraseEmbedder, held: str, preset: str
) -> dict:
    """p50/p99 of one in-process suggestion with the state's phrases already embedded."""
    train = [d for d in demos if d.session.participant != held]
    test = [d for d in demos if d.session.participant == held]
    model = annotated_model(train)
    from backend.learning.evaluation import fit_distance

    distance = fit_distance(model, embedder=embedder)
    trials = [t for d in train for t in trial_recordings(d)]
    policy = KNNPolicy().fit(
        model, trials, distance=distance, embedder=embedder, params=PolicyParams(preset=preset)
    )
    matcher = policy.executed_action_matcher()
    names = model.params["oracle"]["skills"]
    skill_id = {s: i for i, s in enumerate(names)}
    states: list[PolicyState] = []
    for demo in test:
        trs = trial_recordings(demo)
        matcher.add_sessions(trs)
        texts = sorted({p.text for p in demo.child_phrases} | {p.text for p in demo.robot_phrases})
        emb = dict(zip(texts, embedder.embed(texts), strict=True))
        acts_by_trial: dict[int, list] = {}
        for ta in true_actions(demo):
            tr = _trial_of(trs, ta.start_s, ta.end_s)
            if tr is not None:
                acts_by_trial.setdefault(tr.trial_index, []).append((tr, ta))
        for pairs in acts_by_trial.values():
            tr = pairs[0][0]
            skill = skill_id.get(pairs[0][1].skill)
            if skill is None:
                continue
            history: list[int] = []
            for t in range(1, len(pairs) + 1):
                prev = pairs[t - 1][1]
                a = action_from_span(tr, start_s=prev.start_s, end_s=prev.end_s)
                history.append(
                    matcher.behavior_of(skill, a, emb.get(a.phrase) if a.phrase else None)
                )
                nxt = pairs[t][1].start_s if t < len(pairs) else tr.end_s
                s, e = state_window_s(
                    previous_start_s=prev.start_s, previous_end_s=prev.end_s, next_start_s=nxt
                )
                states.append(
                    PolicyState(
                        skill=skill,
                        history=tuple(history),
                        child=child_state_from_trial(tr, start_s=s, end_s=e, embeddings=emb),
                    )
                )
    for st in states[:20]:  # warm-up (numba, caches)
        policy.suggest(st)
    times, cpu = [], []
    for _ in range(3):
        for st in states:
            t0, c0 = time.perf_counter(), time.process_time()
            policy.suggest(st)
            times.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
    wall_ms, cpu_ms = np.asarray(times), np.asarray(cpu)
    # Wall time depends on what else the machine runs: report its load and the CPU time too.
    return {
        "preset": preset,
        "n_calls": len(wall_ms),
        "p50_ms": float(np.percentile(wall_ms, 50)),
        "p99_ms": float(np.percentile(wall_ms, 99)),
        "max_ms": float(wall_ms.max()),
        "cpu_p50_ms": float(np.percentile(cpu_ms, 50)),
        "cpu_p99_ms": float(np.percentile(cpu_ms, 99)),
        "load_avg_1min": os.getloadavg()[0],
        "table_entries": int(np.mean([len(policy.table(s)) for s in policy.skills_])),
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--data", type=Path, help="directory of bundles (default: simulate the paper's 4x4x9)"
    )
    ap.add_argument("--quick", action="store_true", help="2 folds, learning curve 1/4/12")
    ap.add_argument("--skip", nargs="*", default=[], choices=["table", "curve", "latency"])
    ap.add_argument("--json", type=Path, help="write all figures here")
    ap.add_argument(
        "--seed",
        type=int,
        default=0,
        help="simulator seed of the dataset (the unseen-wording test sessions use seed + 1)",
    )
    ap.add_argument(
        "--wizards",
        type=int,
        default=1,
        help="wizards teaching the simulated participants (each in their own wording and "
        "gestures; the training folds then mix them)",
    )
    ap.add_argument(
        "--recorded-gestures",
        type=Path,
        nargs="?",
        const=MSR,
        help="draw the gestures a recording has a class for from this tlfd.gestures/1 file "
        "(each simulated person moves as one recorded subject; default file: the real MSR "
        "Action3D gestures in shared/data)",
    )
    args = ap.parse_args(argv)

    t_all = time.perf_counter()
    embedder = PhraseEmbedder()
    embedder.embed(["warm up"])
    # What the simulated children did, per test set (none for --data).
    truths: dict[str, list[TrueResponse]] = {"held-out": [], "unseen wording": []}
    if args.data:
        demos = [read_bundle(p) for p in sorted(args.data.glob("*.json*"))]
        alt = None
    else:
        demos = simulate(
            "standard", args.seed, args.wizards, args.recorded_gestures, truths["held-out"]
        )
        alt = simulate(
            "alternative",
            args.seed + 1,
            args.wizards,
            args.recorded_gestures,
            truths["unseen wording"],
        )
    parts = sorted({d.session.participant for d in demos})
    folds = parts[-2:] if args.quick else parts
    figures: dict[str, Any] = {"folds": folds, "n_sessions": len(demos)}

    if "table" not in args.skip:
        tab = table_one(demos, embedder, folds, alt)
        rec = tab["records"]
        print("\n== Table I, held-out participants (pooled over folds " + ",".join(folds) + ") ==")
        for name in ("held-out", "unseen wording"):
            cols = {
                f"{cond} {preset}": pool(rec[f"{cond}/{preset}/{name}"])
                for cond in ("unrepaired", "skills given", "repaired")
                for preset in PRESETS
                if f"{cond}/{preset}/{name}" in rec
            }
            if not cols:
                continue
            print(f"\n-- test: {name} --")
            print(format_tables_side_by_side(cols))
            for k, v in cols.items():
                print(f"{k:<22} {summary(v)}")
        figures["by_answer"] = {}
        for name, truth in truths.items():
            if not truth:
                continue
            answers = {
                cond: by_answer(rec[f"{cond}/default/{name}"], truth)
                for cond in ("unrepaired", "skills given", "repaired")
            }
            print(
                f"\n-- {name}, default preset: decisions on the child's answer, by what the "
                "simulated child did --"
            )
            print(format_by_answer(answers))
            figures["by_answer"][name] = answers
        print("\nclustering of the learned (unrepaired) models, per fold:")
        for c in tab["clustering"]:
            print(
                f"  segmentation F1 {c['segmentation']['f1']:.3f}  skills acc {c['skills']['accuracy']:.3f} "
                f"({c['skills']['clusters']} clusters)  behaviors acc {c['behaviors']['accuracy']:.3f} "
                f"({c['behaviors']['clusters']} clusters)  threshold {c['calibration']['threshold']:.3f} "
                f"calibration certain/uncertain {c['calibration'].get('accuracy_certain')}/{c['calibration'].get('accuracy_uncertain')}"
            )
        print(f"learning time per fold (s): {', '.join(f'{t:.1f}' for t in tab['learn_s'])}")
        figures["table"] = {k: pool(v)["policy"] for k, v in rec.items()}
        figures["clustering"] = tab["clustering"]

    if "curve" not in args.skip:
        sizes = (1, 4, 12) if args.quick else (1, 2, 4, 8, 12)
        curve = learning_curve(demos, embedder, folds[-1:] if args.quick else folds[-2:], sizes)
        print("\n== Learning curve (default preset; accuracy on held-out participants) ==")
        conds = ("unrepaired", "count given", "repaired")
        print("sessions  " + "".join(f"{c:<20}" for c in conds))
        figures["curve"] = {}
        for n in sizes:
            if not curve["unrepaired"].get(n):
                continue
            cells = {c: pool(curve[c][n])["policy"]["all"]["all"] for c in conds}
            texts = [f"{x['accuracy']:.3f} (n={x['n']})" for x in cells.values()]
            print(f"{n:>8}  " + "".join(f"{t:<20}" for t in texts))
            figures["curve"][n] = cells

    if "latency" not in args.skip:
        print("\n== Latency of one suggestion (phrases pre-embedded, in-process) ==")
        figures["latency"] = []
        for preset in PRESETS:
            lat = latency(demos, embedder, folds[-1], preset)
            figures["latency"].append(lat)
            print(
                f"{preset:<8} wall p50 {lat['p50_ms']:.2f} ms  p99 {lat['p99_ms']:.2f} ms  "
                f"max {lat['max_ms']:.2f} ms  cpu p50 {lat['cpu_p50_ms']:.2f} ms  "
                f"p99 {lat['cpu_p99_ms']:.2f} ms  ({lat['n_calls']} calls, ~{lat['table_entries']} "
                f"entries per skill, load average {lat['load_avg_1min']:.1f} on {os.cpu_count()} cores)"
            )

    print(f"\ntotal {time.perf_counter() - t_all:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
