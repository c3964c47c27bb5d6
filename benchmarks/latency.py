"""Latency figures the benchmarks print: n, p50, p95 and max of samples in milliseconds."""

from __future__ import annotations

from typing import Any

import numpy as np


def latency_summary(samples_ms: list[float]) -> dict[str, Any]:
    """``{"n", "p50_ms", "p95_ms", "max_ms"}`` of ``samples_ms`` (None for no samples)."""
    if not samples_ms:
        return {"n": 0, "p50_ms": None, "p95_ms": None, "max_ms": None}
    a = np.asarray(samples_ms)
    return {
        "n": len(samples_ms),
        "p50_ms": round(float(np.percentile(a, 50)), 2),
        "p95_ms": round(float(np.percentile(a, 95)), 2),
        "max_ms": round(float(a.max()), 2),
    }
