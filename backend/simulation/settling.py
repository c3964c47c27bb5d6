"""Arms that settle elsewhere: a tracked person's rest posture moving within a session.

Nobody rests their hands in one place for a whole session: between takes of MSR Action3D a
subject's idle hand starts 2-7 cm (sd per axis) from where it started the take before.
:func:`settle_arms` adds that to a demonstration's robot stream (the wizard's tracked upper
body), a check of the segmentation's ``moving_rest`` (``bench_learning.py --sections rest``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from backend.demonstrations.bundle import Demonstration

SETTLE_S = 0.5
"""How long settling into a new rest takes (s)."""


def settle_arms(
    demo: Demonstration, *, sd_m: float, at: str = "trials", random_state: int
) -> Demonstration:
    """``demo`` with the wizard's arms settling elsewhere now and then.

    Each arm moves by an offset (``sd_m`` per axis, metres), hand and elbow together so the
    forearm keeps its length, drawn afresh each time (around where the arms first rested).
    ``at="trials"``: at each trial start (the wizard settled while the child played; the
    trials are cut there, so each holds one offset); ``at="random"``: at random moments,
    about one per trial, eased over :data:`SETTLE_S`.
    Phrases, events and annotations are unchanged.
    """
    if at not in ("trials", "random"):
        raise ValueError(f"at must be 'trials' or 'random', got {at!r}")
    rng = np.random.default_rng(random_state)
    stream = demo.robot_joints
    t = stream.t0 + np.arange(stream.n_frames) / stream.rate_hz
    starts = sorted(e.t for e in demo.events if e.type == "trial_start")
    if at == "trials":
        moments = np.asarray(starts, dtype=np.float64)
    else:
        lo, hi = (float(t[0]), float(t[-1])) if len(t) else (0.0, 0.0)
        moments = np.sort(rng.uniform(lo, hi, size=rng.poisson(max(len(starts), 1))))
    offset = np.zeros((len(t), 12))
    for m in moments:
        arm = rng.normal(0.0, sd_m, (2, 3))
        # At a trial start a step: the recording is cut there (each trial holds still).
        ease = (t >= m) if at == "trials" else np.clip((t - m) / SETTLE_S, 0.0, 1.0)
        ease = np.asarray(ease, dtype=np.float64)[:, None]
        offset = offset * (1.0 - ease) + np.concatenate([arm[0], arm[0], arm[1], arm[1]]) * ease
    moved = dataclasses.replace(stream, frames=stream.frames + offset)
    return dataclasses.replace(demo, robot_joints=moved)
