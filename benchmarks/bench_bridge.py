"""Robot bridge benchmark: retargeting error, command latency, real-time simulation.

    python benchmarks/bench_bridge.py [--json] [--quick]

1. Retargeting error: |NAO hand after IK − target|, the target being the demonstrator's
   shoulder-to-hand vector scaled by NAO arm length / demonstrator arm length (estimated from
   the frames, as the bridge does for each ``perform``), over every tracked arm-frame of
   (a) the bundled simulated dataset's robot actions (``backend.simulation.simulate_dataset``,
   annotated action spans) and (b) the 364 real MSR Action3D arm gestures. Median, p95,
   share of arm-frames out of NAO's reach (clamped) and retarget time per frame.
2. Latency, against a bridge child process with its viser view on: teleoperation frame
   received → first measured joint motion (reported by the bridge), perform received →
   first motion, and the client-side time from sending a frame to the first state message
   showing motion (includes the 20 Hz state period).
3. Real time: a 20 Hz teleoperation stream for ``--stream-s`` seconds; the simulation clock
   vs the wall clock, control overruns, and the bridge process's CPU use.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from robot_bridge import kinematics as kin  # noqa: E402
from robot_bridge import retarget as rt  # noqa: E402
from robot_bridge.client import BridgeClient  # noqa: E402
from robot_bridge.process import start_bridge_process  # noqa: E402

MSR_PATH = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "msr-action3d-arm-gestures.json"
)
ARMS = ((1, kin.LEFT), (-1, kin.RIGHT))


def _errors(frames: np.ndarray, rate_hz: float) -> tuple[np.ndarray, int, int]:
    q, report = rt.retarget_trajectory(frames, rate_hz=rate_hz)
    out = []
    for side, arm in ARMS:
        h, e = (0, 3) if side > 0 else (6, 9)
        ok = np.isfinite(frames[:, h : h + 3]).all(1) & np.isfinite(frames[:, e : e + 3]).all(1)
        if not ok.any():
            continue
        targets = rt.arm_targets(frames[ok], report.scale, side)
        sl = slice(arm.joint_slice.start, arm.joint_slice.start + 4)
        out.append(rt.hand_errors_m(arm, q[ok, sl], targets))
    err = np.concatenate(out) if out else np.zeros(0)
    return err, report.n_reach_clamped, len(err)


def _summary(clips: list[tuple[np.ndarray, float]]) -> dict[str, float | int]:
    t0 = time.perf_counter()
    errs, clamped, n = [], 0, 0
    for frames, rate in clips:
        e, c, k = _errors(frames, rate)
        errs.append(e)
        clamped += c
        n += k
    dt = time.perf_counter() - t0
    err = np.concatenate(errs)
    n_frames = sum(len(f) for f, _ in clips)
    return {
        "clips": len(clips),
        "arm_frames": int(n),
        "median_mm": round(float(np.median(err)) * 1e3, 2),
        "p95_mm": round(float(np.percentile(err, 95)) * 1e3, 1),
        "max_mm": round(float(err.max()) * 1e3, 1),
        "reach_clamped_share": round(clamped / max(n, 1), 4),
        "retarget_ms_per_frame": round(dt / max(n_frames, 1) * 1e3, 3),
    }


def bench_retargeting(quick: bool) -> dict[str, object]:
    out: dict[str, object] = {}
    try:
        from backend.simulation.session import simulate_dataset

        demos = simulate_dataset(n_participants=2 if quick else 4, n_sessions=2 if quick else 4)
        clips = []
        for d in demos:
            for a in (d.annotations or {}).get("actions", []):
                frames = d.robot_joints.window(a["start"], a["end"])
                if len(frames) >= 2:
                    clips.append((frames, d.robot_joints.rate_hz))
        out["bundled_dataset"] = _summary(clips)
    except ImportError as exc:
        out["bundled_dataset"] = {"error": f"simulate_dataset unavailable: {exc}"}
    if MSR_PATH.exists():
        gestures = json.loads(MSR_PATH.read_text())["gestures"]
        if quick:
            gestures = gestures[::4]
        out["msr_action3d"] = _summary(
            [(np.array(g["frames"], dtype=np.float64), g["rate_hz"]) for g in gestures]
        )
    return out


def bench_teleop_smoothing(
    quick: bool, *, min_cutoff_hz: float = 4.0, beta: float = 30.0
) -> dict[str, object]:
    """Live path on the MSR gestures replayed at 20 Hz: One-Euro smoothing + warm-started IK.

    The right hand's tracked positions are compared with a lag-free reference (zero-phase
    4 Hz low-pass of the same frames): the raw frames' RMS deviation is the tracker jitter,
    the filtered frames' is what jitter and lag remain; the lag is the shift (ms) that best
    aligns filtered with reference.
    """
    if not MSR_PATH.exists():
        return {"error": "MSR gestures unavailable"}
    from scipy.signal import butter, filtfilt

    gestures = json.loads(MSR_PATH.read_text())["gestures"][:: 8 if quick else 2]
    dev_raw, dev_f, lags, ms = [], [], [], []
    b, a = butter(2, 4.0 / 10.0)
    for g in gestures:
        frames = np.array(g["frames"], dtype=np.float64)
        live = rt.StreamRetargeter(
            scale=rt.estimate_body_scale(frames), min_cutoff_hz=min_cutoff_hz, beta=beta
        )
        hs = []
        t0 = time.perf_counter()
        for i, f in enumerate(frames):
            live.update(f, t_s=i / 20.0)
            hs.append(live.last_filtered_frame[6:9])  # filtered right hand (body frame)
        ms.append((time.perf_counter() - t0) / len(frames) * 1e3)
        ref = filtfilt(b, a, frames[:, 6:9], axis=0, padlen=min(len(frames) - 1, 9))
        h = np.array(hs)
        dev_raw.append(np.sqrt(np.mean(np.sum((frames[:, 6:9] - ref) ** 2, axis=1))))
        dev_f.append(np.sqrt(np.mean(np.sum((h - ref) ** 2, axis=1))))
        errs = [np.mean((h[k:] - ref[: len(ref) - k]) ** 2) for k in range(0, 5)]
        lags.append(50.0 * int(np.argmin(errs)))
    return {
        "gestures": len(gestures),
        "hand_deviation_rms_mm_raw": round(float(np.median(dev_raw)) * 1e3, 2),
        "hand_deviation_rms_mm_filtered": round(float(np.median(dev_f)) * 1e3, 2),
        "hand_lag_ms_median": float(np.median(lags)),
        "hand_lag_ms_p90": float(np.percentile(lags, 90)),
        "retarget_ms_per_live_frame": round(float(np.median(ms)), 2),
    }


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _bench_live(ws_url: str, pid: int, stream_s: float, n_probes: int) -> dict[str, object]:
    frames = (
        np.array(json.loads(MSR_PATH.read_text())["gestures"][300]["frames"])
        if MSR_PATH.exists()
        else None
    )
    states: list[tuple[float, np.ndarray]] = []

    def on_state(s: object) -> None:
        states.append((time.perf_counter(), np.array(s.positions_rad)))  # type: ignore[attr-defined]

    c = BridgeClient(ws_url, on_state=on_state)
    await c.start()
    await c.wait_connected(timeout_s=10)
    await c.resume()
    poses = [
        [0.3, 0.25, -0.1, 0.25, 0.2, -0.05, -0.3, 0.25, -0.1, -0.25, 0.2, -0.05],
        [0.22, 0.05, -0.6, 0.23, 0.0, -0.27, -0.22, 0.05, -0.6, -0.23, 0.0, -0.27],
    ]
    follow_ms, e2e_ms, perform_ms = [], [], []
    for k in range(n_probes):
        await asyncio.sleep(0.9)  # settle
        before = states[-1][1] if states else None
        t_send = time.perf_counter()
        await c.follow(poses[k % 2])
        seen = None
        while time.perf_counter() - t_send < 1.0 and seen is None:
            await asyncio.sleep(0.001)
            if (
                before is not None
                and states
                and states[-1][0] > t_send
                and np.abs(states[-1][1] - before).max() > 1e-3
            ):
                seen = states[-1][0]
        if seen is not None:
            e2e_ms.append((seen - t_send) * 1e3)
        await asyncio.sleep(0.2)
        s = await c.state()
        if s.command_to_motion_ms is not None:
            follow_ms.append(s.command_to_motion_ms)
    if frames is not None:
        for _ in range(max(3, n_probes // 3)):
            await asyncio.sleep(0.5)
            await c.perform("bench", frames=frames[:40], rate_hz=20.0)
            await asyncio.sleep(0.3)
            s = await c.state()
            if s.command_to_motion_ms is not None:
                perform_ms.append(s.command_to_motion_ms)
            await c.stop()
            await asyncio.sleep(1.5)
            await c.resume()
    # Real time under a 20 Hz stream.
    stream = frames if frames is not None else np.tile(poses[0], (40, 1))
    s0 = await c.state()
    cpu0, w0 = _cpu_s(pid), time.perf_counter()
    rtf = []
    i = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < stream_s:
        await c.follow(stream[i % len(stream)])
        i += 1
        if i % 20 == 0 and c.last_state is not None:
            rtf.append(c.last_state.realtime_factor)
        await asyncio.sleep(max(0.0, t0 + i / 20 - time.perf_counter()))
    s1 = await c.state()
    cpu1, w1 = _cpu_s(pid), time.perf_counter()
    await c.close()

    def stats(x: list[float]) -> dict[str, float | int]:
        if not x:
            return {"n": 0}
        return {
            "n": len(x),
            "median": round(float(np.median(x)), 1),
            "max": round(float(np.max(x)), 1),
        }

    return {
        "follow_frame_to_motion_ms": stats(follow_ms),
        "perform_to_motion_ms": stats(perform_ms),
        "client_send_to_state_showing_motion_ms": stats(e2e_ms),
        "stream": {
            "seconds": round(w1 - w0, 1),
            "frames_sent": i,
            "sim_clock_per_wall_s": round((s1.t_s - s0.t_s) / (w1 - w0), 4),
            "realtime_factor_min": round(min(rtf), 4) if rtf else None,
            "control_overruns": s1.control_overruns - s0.control_overruns,
            "bridge_cpu_share_of_one_core": round((cpu1 - cpu0) / (w1 - w0), 3),
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--stream-s", type=float, default=10.0)
    ap.add_argument("--probes", type=int, default=12)
    args = ap.parse_args()
    result: dict[str, object] = {"cpu_count": os.cpu_count(), "loadavg_at_start": os.getloadavg()}
    result["retargeting"] = bench_retargeting(args.quick)
    result["teleop_smoothing"] = bench_teleop_smoothing(args.quick)
    bp = start_bridge_process(port=0, viser_port=0, audio=False, cwd=str(REPO))
    try:
        result["live"] = asyncio.run(_bench_live(bp.ws_url, bp.pid, args.stream_s, args.probes))
    finally:
        bp.stop()
    result["loadavg_at_end"] = os.getloadavg()
    print(json.dumps(result, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
