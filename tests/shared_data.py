"""Where the shared, read-only data lies: ``../shared`` beside the checkout (as CI lays it),
or ``TLFD_SHARED_DIR``."""

from __future__ import annotations

import os
from pathlib import Path

SHARED_DIR = Path(os.environ.get("TLFD_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
MSR_PATH = SHARED_DIR / "data" / "msr-action3d-arm-gestures.json"
