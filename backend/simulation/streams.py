"""Turning clean motion into a tracked joint stream: rest pose, pasted motion, sway, noise."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from backend.demonstrations.bundle import JointStream
from backend.simulation.config import SimulationConfig
from backend.simulation.motion import Body, add_sway, add_tracker_noise


def paste(frames: np.ndarray, busy: np.ndarray, motion: np.ndarray, first: int) -> bool:
    """Write ``motion`` into ``frames`` from index ``first`` unless that overlaps ``busy``."""
    i0, i1 = max(0, first), min(len(frames), first + len(motion))
    if i0 >= i1 or busy[i0:i1].any():
        return False
    frames[i0:i1] = motion[i0 - first : i1 - first]
    busy[i0:i1] = True
    return True


def render_stream(
    body: Body,
    motions: Sequence[tuple[float, np.ndarray]],
    *,
    start_s: float,
    end_s: float,
    rate_hz: float,
    jitter_m: float,
    config: SimulationConfig,
    rng: np.random.Generator,
    reserved: Sequence[tuple[float, float]] = (),
    fidget: Callable[[], np.ndarray] | None = None,
    fidgets_per_min: float = 0.0,
) -> JointStream:
    """The tracked stream of one person over ``[start_s, end_s)`` at ``rate_hz``.

    ``motions`` are ``(start time in s, clean frames)``, pasted onto the rest pose in order
    (one that would overlap an earlier one is skipped: a person does one thing at a time).
    Fidgets are scattered at ``fidgets_per_min`` outside the motions and the ``reserved``
    spans. Then postural sway and the tracker's jitter, gaps and swaps are added.
    """
    t0 = round(start_s * rate_hz) / rate_hz  # frames sit on the session's grid
    n = max(0, int(np.ceil((end_s - t0) * rate_hz)))
    frames = body.rest_frames(1).repeat(n, axis=0)
    busy = np.zeros(n, dtype=bool)
    for s, motion in motions:
        paste(frames, busy, motion, round((s - t0) * rate_hz))
    for s, e in reserved:  # after the motions: reserved spans only keep fidgets away
        busy[max(0, round((s - t0) * rate_hz)) : max(0, int(np.ceil((e - t0) * rate_hz)))] = True
    if fidget is not None and n:
        for _ in range(rng.poisson(fidgets_per_min * n / rate_hz / 60.0)):
            motion = fidget()
            for _ in range(10):  # look for a free place; give up on a crowded stream
                if paste(frames, busy, motion, int(rng.integers(0, max(1, n - len(motion))))):
                    break
    add_sway(frames, style=body.style, rate_hz=rate_hz, rng=rng)
    lost = add_tracker_noise(
        frames,
        rate_hz=rate_hz,
        jitter_m=jitter_m,
        dropout_rate=config.dropout_rate,
        partial_null_rate=config.partial_null_rate,
        dropout_burst_s=config.dropout_burst_s,
        swaps_per_min=config.swaps_per_min,
        outliers_per_min=config.outliers_per_min,
        rng=rng,
    )
    frames = np.round(frames, 4)  # 0.1 mm is far below tracker noise; keeps bundles small
    return JointStream(t0, rate_hz, frames, lost)
