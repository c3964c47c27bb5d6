"""Console benchmark: accept -> robot command sent, and (with the bridge) -> first joint motion.

    python benchmarks/bench_console.py [--n 20] [--bridge] [--postgres URL] [--json]

An assisted live session on the sandbox store (simulated sessions + their annotated model,
``backend.live.sandbox``), run through the console WebSocket exactly as the page runs it.
For every accepted suggestion whose behavior is not ``End`` (End moves nothing):

* ``to_command``: the server's time from receiving the accept to calling
  ``RobotLink.perform_action`` (measured in ``LiveRuntime``; the decision is written to the
  database concurrently, not before);
* ``to_ack``: ... to the bridge's acknowledgement, which it sends once the robot has started
  the behavior (``--bridge`` only; without a bridge it is the time to the "not connected" error);
* ``first_motion``: the client-side time from sending the accept to the first bridge state
  whose commanded joints differ from before, as the service's bridge link receives it
  (``--bridge``; the bridge pushes a state as soon as a behavior's first setpoint is out,
  besides its 20 Hz ones);
* ``ack_rtt``: the console's round trip, accept sent -> acknowledgement received (includes the
  decision's database write).

``--bridge`` starts the simulated NAO bridge (``python -m robot_bridge``, pybullet) as a child
process and stops it by its PID at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastapi.testclient import TestClient

from backend.api.main import create_app
from backend.config import Settings
from backend.db.session import session_scope
from backend.live.sandbox import store_sandbox
from backend.services.users import create_token, create_user
from benchmarks.latency import latency_summary


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _commanded(client: TestClient) -> list[float] | None:
    link = getattr(client.app.state, "robot", None)  # type: ignore[attr-defined]
    st = getattr(getattr(link, "_client", None), "last_state", None)
    return None if st is None else list(st.commanded_rad)


def _scratch_database(server_url: str) -> tuple[str, Any]:
    """A fresh database on that PostgreSQL server, and how to drop it."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"tlfd_bench_{uuid.uuid4().hex[:10]}"
    admin = create_engine(server_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(server_url).set(database=name).render_as_string(hide_password=False)

    def drop() -> None:
        from backend.db.session import engine_for

        engine_for(url).dispose()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return url, drop


def run(n: int, *, bridge: bool, database_url: str | None) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="bench-console-"))
    drop = None
    if database_url:
        url, drop = _scratch_database(database_url)
    else:
        url = f"sqlite:///{tmp / 'store.db'}"
    settings = Settings(
        data_dir=tmp,
        database_url=url,
        bridge_port=_free_port(),
        viser_port=_free_port(),
    )
    store_sandbox(settings)
    with session_scope(settings) as db:
        user = create_user(
            db, f"bench-{uuid.uuid4().hex[:6]}", "bench-password", "wizard", actor="bench"
        )
        _, token = create_token(db, user, "bench", actor="bench")
    proc = None
    if bridge:
        from backend.services.robot import start_bridge_process

        proc = start_bridge_process(settings)
    samples: dict[str, list[float]] = {
        "to_command": [],
        "to_ack": [],
        "first_motion": [],
        "ack_rtt": [],
    }
    robot_ok = 0
    try:
        with TestClient(create_app(settings), headers={"Authorization": f"Bearer {token}"}) as c:
            if bridge:
                for _ in range(100):
                    if c.get("/api/v1/robot/status").json().get("connected"):
                        break
                    time.sleep(0.1)
            live = c.post(
                "/api/v1/live", json={"participant": "BENCH", "response_window_s": 1.0}
            ).json()
            lid = live["id"]
            with c.websocket_connect(f"/api/v1/live/{lid}/console") as ws:
                state = ws.receive_json()["state"]
                taken = 0
                while taken < n:
                    if state["phase"] == "idle" and state["trial"] is None:
                        ws.send_json(
                            {
                                "type": "command",
                                "command_id": uuid.uuid4().hex,
                                "command": {"kind": "new_trial"},
                            }
                        )
                    while True:
                        msg = ws.receive_json()
                        if msg["type"] == "state":
                            state = msg["state"]
                            if state["pending"] is not None or (
                                state["phase"] == "idle" and state["trial"] is None
                            ):
                                break
                    if state["pending"] is None:
                        continue
                    p = state["pending"]
                    before = _commanded(c)
                    cid = uuid.uuid4().hex
                    t0 = time.perf_counter()
                    ws.send_json(
                        {
                            "type": "command",
                            "command_id": cid,
                            "command": {"kind": "accept", "suggestion_id": p["suggestion_id"]},
                        }
                    )
                    moved = None
                    if bridge and p["behavior"] != "End":
                        while time.perf_counter() - t0 < 3.0:
                            now = _commanded(c)
                            if (
                                now is not None
                                and before is not None
                                and np.max(np.abs(np.subtract(now, before))) > 1e-4
                            ):
                                moved = time.perf_counter() - t0
                                break
                            time.sleep(0.0005)
                    while True:
                        msg = ws.receive_json()
                        if msg["type"] == "ack" and msg["command_id"] == cid:
                            rtt = time.perf_counter() - t0
                            break
                    # the state after the command carries the server-side latencies
                    st = c.get(f"/api/v1/live/{lid}").json()["state"]
                    state = st
                    if p["behavior"] == "End":
                        continue
                    lat = st["last_action"]["latency_ms"]
                    samples["to_command"].append(lat["to_command"])
                    samples["to_ack"].append(lat["to_ack"])
                    samples["ack_rtt"].append(rtt * 1000)
                    if moved is not None:
                        samples["first_motion"].append(moved * 1000)
                    robot_ok += bool(st["last_action"]["robot_ok"])
                    taken += 1
                    print(
                        f"  {taken}/{n}: to_command {lat['to_command']:.1f} ms, to_ack {lat['to_ack']:.1f} ms"
                        + (f", first motion {moved * 1000:.1f} ms" if moved is not None else ""),
                        file=sys.stderr,
                    )
            c.post(
                f"/api/v1/live/{lid}/commands",
                json={"command_id": uuid.uuid4().hex, "command": {"kind": "end"}},
            )
    finally:
        if proc is not None:
            from backend.services.robot import stop_bridge_process

            stop_bridge_process(proc)
        if drop is not None:
            drop()
    return {
        "store": "postgresql" if url.startswith("postgresql") else "sqlite",
        "bridge": bridge,
        "robot_acknowledged": robot_ok,
        **{k: latency_summary(v) for k, v in samples.items()},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="accepted suggestions to measure")
    ap.add_argument("--bridge", action="store_true", help="start the simulated NAO bridge")
    ap.add_argument(
        "--postgres", metavar="URL", help="a PostgreSQL database URL (an empty database)"
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = run(args.n, bridge=args.bridge, database_url=args.postgres)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"store {out['store']}, bridge {'on' if out['bridge'] else 'off'}, robot acknowledged {out['robot_acknowledged']}"
    )
    print(f"{'latency':<14}{'n':>4}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}")
    for k in ("to_command", "to_ack", "first_motion", "ack_rtt"):
        r = out[k]
        if r["n"]:
            print(f"{k:<14}{r['n']:>4}{r['p50_ms']:>10.2f}{r['p95_ms']:>10.2f}{r['max_ms']:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
