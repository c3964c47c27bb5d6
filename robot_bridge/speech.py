"""Speech output for the simulated robot: ``espeak-ng`` audio when it is installed (optional).

The 3D view shows every utterance as a speech bubble whether or not audio plays.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
import threading

log = logging.getLogger(__name__)

# NAO's text-to-speech speaks roughly 2.5 words (~14 characters) per second.
_SECONDS_PER_CHAR = 0.07
_MIN_DURATION_S = 0.8


def estimate_duration_s(text: str) -> float:
    """How long ``text`` takes to say, for the speech bubble and the behavior's end."""
    return max(_MIN_DURATION_S, _SECONDS_PER_CHAR * len(text.strip()) + 0.3)


class Speaker:
    """Says text through ``espeak-ng`` (if found) without blocking; ``stop`` cuts it short."""

    def __init__(
        self, *, enabled: bool = True, voice: str = "en", words_per_minute: int = 150
    ) -> None:
        self.executable = shutil.which("espeak-ng") if enabled else None
        self.voice = voice
        self.words_per_minute = words_per_minute
        self._proc: subprocess.Popen[bytes] | None = None
        self._lock = threading.Lock()

    @property
    def has_audio(self) -> bool:
        return self.executable is not None

    def say(self, text: str) -> float:
        """Start speaking; return the expected duration in seconds."""
        self.stop()
        if self.executable is not None:
            try:
                with self._lock:
                    self._proc = subprocess.Popen(
                        [
                            self.executable,
                            "-v",
                            self.voice,
                            "-s",
                            str(self.words_per_minute),
                            "--",
                            text,
                        ],
                        stdin=subprocess.DEVNULL,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
            except OSError as exc:  # audio is optional: never fail a behavior over it
                log.warning("espeak-ng failed: %s", exc)
        return estimate_duration_s(text)

    def stop(self) -> None:
        with self._lock:
            proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                proc.kill()
