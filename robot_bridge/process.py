"""Start the bridge as a child process and learn its URLs (for ``tlfd demo``/``tlfd bridge``,
tests and benchmarks).

The bridge prints ``tlfd-bridge ready ws=<url> viser=<url|none> robot=<kind>`` on stdout once
it listens (other libraries print there too, so the line is searched for). ``BridgeProcess.stop``
ends that child by its own pid: SIGTERM, then SIGKILL after a grace period.
"""

from __future__ import annotations

import contextlib
import ctypes
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field

READY_PREFIX = "tlfd-bridge ready "


@dataclass
class BridgeProcess:
    proc: subprocess.Popen[str]
    ws_url: str
    viser_url: str | None
    output: list[str] = field(default_factory=list)  # the child's stdout lines so far

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, *, grace_s: float = 5.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=grace_s)
        return int(self.proc.returncode)


def _die_with_parent() -> None:
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def parse_ready_line(line: str) -> tuple[str, str | None] | None:
    """``(ws_url, viser_url)`` from a ready line, else None."""
    if not line.startswith(READY_PREFIX):
        return None
    fields = dict(part.split("=", 1) for part in line[len(READY_PREFIX) :].split() if "=" in part)
    viser = fields.get("viser")
    return fields["ws"], (None if viser in (None, "none") else viser)


def start_bridge_process(
    *,
    port: int = 0,
    viser_port: int | None = 0,
    robot: str = "sim",
    nao_url: str | None = None,
    watchdog_s: float = 2.0,
    audio: bool = True,
    extra_args: tuple[str, ...] = (),
    timeout_s: float = 30.0,
    cwd: str | None = None,
    die_with_parent: bool = False,
) -> BridgeProcess:
    """Spawn ``python -m robot_bridge`` (127.0.0.1; port 0 = a free port) and wait until ready.

    ``die_with_parent`` (Linux): the bridge gets SIGTERM when this process dies, however it
    dies, so a killed service never leaves a robot bridge behind.
    """
    cmd = [sys.executable, "-m", "robot_bridge", "--port", str(port), "--robot", robot]
    cmd += ["--viser-port", str(-1 if viser_port is None else viser_port)]
    cmd += ["--watchdog-s", str(watchdog_s)]
    if nao_url:
        cmd += ["--nao-url", nao_url]
    if not audio:
        cmd.append("--no-audio")
    cmd += list(extra_args)
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        text=True,
        bufsize=1,
        cwd=cwd,
        preexec_fn=_die_with_parent if die_with_parent else None,
    )
    lines: list[str] = []
    found: list[tuple[str, str | None]] = []
    ready = threading.Event()

    def drain() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            parsed = parse_ready_line(line.strip())
            if parsed is not None and not found:
                found.append(parsed)
                ready.set()
        ready.set()  # EOF: the child died

    threading.Thread(target=drain, name=f"bridge-{proc.pid}-stdout", daemon=True).start()
    if not ready.wait(timeout_s) or not found:
        bp = BridgeProcess(proc, "", None, lines)
        bp.stop(grace_s=2.0)
        raise RuntimeError(f"bridge did not become ready (exit {proc.returncode}): {lines[-5:]}")
    return BridgeProcess(proc, found[0][0], found[0][1], lines)
