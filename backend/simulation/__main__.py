"""``python -m backend.simulation --out DIR``: write a simulated dataset, one bundle per session.

The same options as ``tlfd simulate`` (:func:`add_arguments`, :func:`dataset_from_args`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from backend.demonstrations.bundle import Demonstration
from backend.simulation.config import SimulationConfig
from backend.simulation.session import simulate_dataset, write_dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The dataset's options: size, seed, wizards, wording, robot scale, recorded gestures."""
    parser.add_argument("--out", "-o", type=Path, required=True, help="directory for the bundles")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--participants", type=int, default=4)
    parser.add_argument("--sessions", type=int, default=4, help="sessions per participant")
    parser.add_argument("--trials", type=int, default=9, help="trials per session")
    parser.add_argument("--gzip", action="store_true", help="write .json.gz")
    parser.add_argument("--wizards", type=int, default=1, help="number of wizards (W1, W2, ...)")
    parser.add_argument(
        "--wording", choices=("standard", "alternative", "mixed"), default="standard"
    )
    parser.add_argument("--robot-scale", action="store_true", help="NAO-sized robot motion")
    parser.add_argument(
        "--skills-per-participant",
        type=int,
        help="each child is taught only their own targets, this many of the skills "
        "(default: every child every skill)",
    )
    parser.add_argument(
        "--recorded-gestures",
        type=Path,
        help="a tlfd.gestures/1 file (e.g. shared/data/msr-action3d-arm-gestures.json): the "
        "gestures it has a class for are its recordings, each person moving as one subject",
    )


def dataset_from_args(args: argparse.Namespace) -> list[Demonstration]:
    """The dataset :func:`add_arguments`' options describe (``ValueError`` names a bad one)."""
    config = SimulationConfig(
        n_wizards=args.wizards,
        wording=args.wording,
        robot_scale=args.robot_scale,
        recorded_gestures=str(args.recorded_gestures) if args.recorded_gestures else None,
    )
    return simulate_dataset(
        n_participants=args.participants,
        n_sessions=args.sessions,
        n_trials=args.trials,
        random_state=args.seed,
        config=config,
        skills_per_participant=args.skills_per_participant,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m backend.simulation", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        demos = dataset_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    paths = write_dataset(args.out, demos, gzip=args.gzip)
    n_trials = sum(len(d.trials()) for d in demos)
    print(f"wrote {len(paths)} sessions ({n_trials} trials) to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
