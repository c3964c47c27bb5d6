"""The bundled simulated dataset through the store and the CLI, and `tlfd demo` as a newcomer runs it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from backend.cli import main
from backend.config import Settings
from backend.db.session import session_scope
from backend.demonstrations import bundle_to_dict, read_bundle
from backend.services import sessions as service
from backend.simulation import simulate_dataset
from tests.servers import free_ports


@pytest.fixture(scope="module")
def two_sessions():  # type: ignore[no-untyped-def]
    return simulate_dataset(n_participants=1, n_sessions=2, random_state=3)


def test_simulated_round_trip_through_the_store(settings: Settings, two_sessions) -> None:
    with session_scope(settings) as db:
        service.import_demonstrations(db, two_sessions, actor="tester")
    with session_scope(settings) as db:
        for demo in two_sessions:
            assert bundle_to_dict(
                service.load_demonstration(db, demo.session.id)
            ) == bundle_to_dict(demo)
        assert [s.n_trials for s in service.list_sessions(db)] == [9, 9]


def test_simulate_then_import_cli(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bundles"
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--participants",
                "1",
                "--sessions",
                "2",
                "--seed",
                "5",
                "--gzip",
                "--json",
            ]
        )
        == 0
    )
    paths = json.loads(capsys.readouterr().out)
    assert len(paths) == 2 and all(p.endswith(".json.gz") for p in paths)
    data = tmp_path / "data"
    assert main(["import", *paths, "--data-dir", str(data), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 2
    assert (
        main(
            ["export", "--all", "--out", str(tmp_path / "back"), "--data-dir", str(data), "--json"]
        )
        == 0
    )
    for original, exported in zip(
        sorted(paths), sorted(json.loads(capsys.readouterr().out)), strict=True
    ):
        assert bundle_to_dict(read_bundle(original)) == bundle_to_dict(read_bundle(exported))


@pytest.mark.slow
def test_tlfd_demo_serves_the_bundled_dataset(tmp_path: Path) -> None:
    port, bridge_port, viser_port = free_ports(3)
    env = {
        **os.environ,
        "TLFD_DATA_DIR": str(tmp_path / "data"),
        "TLFD_BRIDGE_PORT": str(bridge_port),
        "TLFD_VISER_PORT": str(viser_port),
    }
    env.pop("DATABASE_URL", None)
    env["TLFD_ADMIN_PASSWORD"] = "demo-password"
    proc = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "demo", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90
        health = None
        while time.monotonic() < deadline:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=2).json()
                break
            except httpx.HTTPError:
                assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
                time.sleep(0.3)
        assert health is not None, "tlfd demo did not come up"
        assert health["sessions"] == 16
        assert httpx.get(f"http://127.0.0.1:{port}/api/v1/sessions").status_code == 401
        login = {"username": "admin", "password": "demo-password"}
        cookie = httpx.post(f"http://127.0.0.1:{port}/api/v1/auth/login", json=login).cookies
        auth = {"Cookie": f"tlfd_session={cookie['tlfd_session']}"}
        sessions = httpx.get(f"http://127.0.0.1:{port}/api/v1/sessions", headers=auth).json()
        assert sum(s["n_trials"] for s in sessions) == 144
        assert len({s["participant"] for s in sessions}) == 4
        # ... and learned a model from them, the console's active one
        models = httpx.get(f"http://127.0.0.1:{port}/api/v1/models", headers=auth).json()
        assert [(m["status"], m["active"]) for m in models] == [("ready", True)]
        assert "Transparent LfD Console" in httpx.get(f"http://127.0.0.1:{port}/").text
        robot = {}
        for _ in range(50):  # the app connects to the bridge it started in the background
            robot = httpx.get(f"http://127.0.0.1:{port}/api/v1/robot/status", headers=auth).json()
            if robot.get("connected"):
                break
            time.sleep(0.2)
        assert robot["connected"] and robot["robot"], robot
    finally:
        if proc.poll() is None:  # a server that already exited has told why above
            os.kill(proc.pid, signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
    assert f"http://127.0.0.1:{port}/" in out
    assert f"log in at http://127.0.0.1:{port}/login as 'admin'" in out
