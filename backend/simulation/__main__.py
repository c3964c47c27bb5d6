"""``python -m backend.simulation --out DIR``: write a simulated dataset, one bundle per session."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from backend.simulation.config import SimulationConfig
from backend.simulation.session import simulate_dataset, write_dataset


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m backend.simulation", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="directory for the bundles")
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
    args = parser.parse_args(argv)
    config = SimulationConfig(
        n_wizards=args.wizards, wording=args.wording, robot_scale=args.robot_scale
    )
    demos = simulate_dataset(
        n_participants=args.participants,
        n_sessions=args.sessions,
        n_trials=args.trials,
        random_state=args.seed,
        config=config,
    )
    paths = write_dataset(args.out, demos, gzip=args.gzip)
    n_trials = sum(len(d.trials()) for d in demos)
    print(f"wrote {len(paths)} sessions ({n_trials} trials) to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
