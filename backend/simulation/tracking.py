"""Rigs other than the simulator's: the wizard out of the tracker's view, faster frames.

The simulator's own dropouts (``SimulationConfig.dropout_rate``) are bursts of a fraction of
a second. A real rig also loses a person for longer: the wizard steps out of the camera's
view, turns away, or the tracker locks onto someone else. :func:`lose_tracking` adds that to
a demonstration's robot stream (the wizard's tracked upper body), a check of how D_a treats
an unknown gesture (``bench_learning.py --sections lost``). :func:`interpolate_up` gives the
robot stream at a higher rate whose frames are interpolated, not measured (a sensor's frames
upsampled to a rig's clock): the tracker noise is then no longer white from frame to frame
(``bench_learning.py --sections rates``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from backend.demonstrations.bundle import Demonstration


def lose_tracking(
    demo: Demonstration,
    *,
    whole_trials: int = 0,
    bursts: int = 0,
    burst_s: float = 3.0,
    random_state: int,
) -> Demonstration:
    """``demo`` with the robot stream's frames lost (``null`` whole) in places.

    ``whole_trials``: that many trials, drawn at random, lose every frame (the trial's actions
    are then known by their words alone); ``bursts``: that many stretches of ``burst_s``
    seconds, at random moments, lose theirs. Phrases, events and annotations are unchanged.
    """
    if whole_trials < 0 or bursts < 0 or burst_s <= 0:
        raise ValueError(
            f"whole_trials and bursts must be >= 0 and burst_s > 0, got {whole_trials}, "
            f"{bursts}, {burst_s}"
        )
    rng = np.random.default_rng(random_state)
    stream = demo.robot_joints
    t = stream.t0 + np.arange(stream.n_frames) / stream.rate_hz
    lost = np.zeros(len(t), dtype=bool)
    starts = sorted(e.t for e in demo.events if e.type == "trial_start")
    ends = [*starts[1:], np.inf]
    for k in rng.choice(len(starts), size=min(whole_trials, len(starts)), replace=False):
        lost |= (t >= starts[k]) & (t < ends[k])
    if len(t):
        for m in rng.uniform(t[0], max(t[0], t[-1] - burst_s), size=bursts):
            lost |= (t >= m) & (t < m + burst_s)
    frames = np.where(lost[:, None], np.nan, stream.frames)
    gone = dataclasses.replace(stream, frames=frames, lost=stream.lost | lost)
    return dataclasses.replace(demo, robot_joints=gone)


def interpolate_up(demo: Demonstration, *, rate_hz: float) -> Demonstration:
    """``demo`` with its robot stream linearly interpolated to ``rate_hz``
    (:meth:`JointStream.resampled`)."""
    return dataclasses.replace(demo, robot_joints=demo.robot_joints.resampled(rate_hz))
