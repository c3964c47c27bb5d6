"""Load: N concurrent suggestion clients against the real service on loopback.

The service (``python -m backend.cli serve``, its own process, 127.0.0.1) runs on a store with
the bundled simulated dataset (16 sessions) and a model of it; each client (its own
``httpx.AsyncClient`` and connection, a bearer token) POSTs ``/api/v1/models/{id}/suggest``
``--rate`` times a second with a realistic child state (the participant's joints and phrases
over the state window, the trial's behavior history), taken from the stored sessions. The
state's phrases are already embedded: the service embedded every phrase of the stored
sessions when it fitted the policy, at start-up. Prints errors, p50/p99/max latency and
throughput; exits 1 if any request failed.

    python benchmarks/bench_load.py                              # issue #4: 20 consoles x 2/s, 30 s
    python benchmarks/bench_load.py --seconds 10                 # the CI run (scripts/test.sh)
    python benchmarks/bench_load.py --clients 50 --rate 1        # 50 clients once a second
    python benchmarks/bench_load.py --store DIR                  # keep / reuse the store in DIR

Measuring starts once the service says it is warm (``/api/v1/health`` ``ready``: the embedder
loaded, the active model's policy fitted) and every client has its connection open (as a
console has), so the figures are the service's steady state; the first suggestion's time is
printed on its own. The machine's load average is printed beside the figures: on a shared
machine, other processes' CPU shows up in the tail.

The model is learned by the pipeline (``--model learned``, under a minute on 2 cores the first
time; cached in ``--store``) or is the annotated oracle (``--model oracle``): the suggestion
path is the same for both.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402

from backend.config import Settings  # noqa: E402


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- the store


def prepare_store(settings: Settings, kind: str) -> int:
    """Bundled dataset and a model of the wanted kind (reused when the store has one); its id."""
    from sqlalchemy import select

    from backend.cli import ensure_bundled_dataset
    from backend.db.migrate import upgrade_to_head
    from backend.db.models import ModelVersion
    from backend.db.session import session_scope

    upgrade_to_head(settings)
    ensure_bundled_dataset(settings)
    with session_scope(settings) as db:
        found = db.scalar(
            select(ModelVersion.id).where(ModelVersion.name == f"bench-load {kind}").limit(1)
        )
    if found is not None:
        log(f"reusing model {found} ({kind}) from {settings.resolved_database_url}")
        return found
    t0 = time.perf_counter()
    if kind == "learned":
        from backend.services.models import learn_model

        log("learning a model from the 16 sessions (once per store) ...")
        model_id = learn_model(settings, name=f"bench-load {kind}", actor="bench").id
    else:
        model_id = _store_oracle(settings, name=f"bench-load {kind}")
    log(f"model {model_id} ({kind}) ready in {time.perf_counter() - t0:.0f} s")
    return model_id


def _store_oracle(settings: Settings, *, name: str) -> int:
    from backend.db.session import session_scope
    from backend.learning.evaluation import annotated_model, fit_distance
    from backend.learning.policy import PolicyParams
    from backend.services.embedding import shared_embedder
    from backend.services.models import store_model
    from backend.services.sessions import content_sha256, load_demonstrations

    with session_scope(settings) as db:
        demos = load_demonstrations(db, include_annotations=True)
    model = annotated_model(demos)
    distance = fit_distance(model, embedder=shared_embedder(settings.embedding_model))
    with session_scope(settings) as db:
        return store_model(
            db,
            model,
            name=name,
            preset="default",
            learning_params={},
            session_hashes={d.session.id: content_sha256(d) for d in demos},
            distance_state=distance.to_dict(),
            warnings=[],
            timing_s={},
            actor="bench",
            policy_params={"params": PolicyParams().to_dict()},
        ).id


def suggestion_requests(settings: Settings, model_id: int) -> list[dict[str, Any]]:
    """One request per action after the first of every trial: the skill, the behaviors so far,
    and the child's joints and phrases from the previous action's start to the state window's
    end (what the live console sends)."""
    from backend.db.session import session_scope
    from backend.learning.states import state_window_s
    from backend.services.models import get_version
    from backend.services.sessions import load_demonstrations

    with session_scope(settings) as db:
        row = get_version(db, model_id, with_actions=True)
        actions = [a for a in row.actions if not a.deleted and a.behavior >= 0]
        demos = {d.session.id: d for d in load_demonstrations(db, row.session_keys)}
    by_trial: dict[tuple[str, int], list[Any]] = {}
    for a in actions:
        by_trial.setdefault((a.session_key, a.trial_index), []).append(a)
    out = []
    for (key, _), acts in sorted(by_trial.items()):
        acts.sort(key=lambda a: a.start_s)
        child = demos[key].child_joints
        for i in range(1, len(acts)):
            prev, nxt = acts[i - 1], acts[i]
            start, end = state_window_s(
                previous_start_s=prev.start_s, previous_end_s=prev.end_s, next_start_s=nxt.start_s
            )
            frames = [
                [None if math.isnan(v) else round(float(v), 4) for v in f]
                for f in child.window(start, end)
            ]
            phrases = [
                {"text": p.text, "start": p.start, "end": p.end}
                for p in demos[key].child_phrases
                if start <= p.start < end
            ]
            out.append(
                {
                    "skill": prev.skill,
                    "history": [a.behavior for a in acts[:i]],
                    "child": {
                        "rate_hz": child.rate_hz,
                        "frames": frames,
                        "phrases": phrases,
                        "start_s": start,
                        "end_s": end,
                    },
                }
            )
    return out


def admin_token(settings: Settings) -> str:
    import secrets

    from backend.db.session import session_scope
    from backend.services.users import create_token, create_user

    with session_scope(settings) as db:
        user = create_user(
            db, f"bench-{secrets.token_hex(4)}", secrets.token_urlsafe(16), "admin", actor="bench"
        )
        return create_token(db, user, "bench_load", actor="bench")[1]


# --------------------------------------------------------------------------- the server


SERVE = [sys.executable, "-m", "backend.cli", "serve", "--host", "127.0.0.1"]


class Server:
    def __init__(self, settings: Settings, log_path: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("TLFD_")}
        env.update(
            TLFD_DATA_DIR=str(settings.data_dir),
            DATABASE_URL=settings.resolved_database_url,
            TLFD_BRIDGE_PORT=str(_free_port()),
            HF_HUB_OFFLINE="1",
        )
        self._log = open(log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [*SERVE, "--port", str(self.port)],
            env=env,
            cwd=ROOT,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        # Up, then warm: the service fits the active model's policy in the background at
        # start-up and says so in /health; a request sent before would wait for that fit.
        t0 = time.monotonic()
        deadline = t0 + 300
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit(f"the server exited: {log_path.read_text()[-2000:]}")
            try:
                res = httpx.get(f"{self.url}/api/v1/health", timeout=2)
                if res.status_code == 200 and res.json().get("ready"):
                    self.warm_s = time.monotonic() - t0
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise SystemExit("the server was not ready in 300 s")

    def cpu_s(self) -> float:
        """The server process's CPU time so far (user + system), from /proc."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


# --------------------------------------------------------------------------- the load


async def client(
    http: httpx.AsyncClient,
    n: int,
    clients: int,
    rate: float,
    url: str,
    bodies: list[bytes],
    seconds: float,
    t_start: float,
    latencies: list[float],
    errors: list[str],
) -> None:
    """Ask ``rate`` times a second (the clients' phases spread over one period), each time
    another state; a late answer delays only this client's next question."""
    period = 1.0 / rate
    phase = period * n / clients
    k = 0
    while phase + k * period < seconds:
        await asyncio.sleep(max(0.0, t_start + phase + k * period - time.perf_counter()))
        body = bodies[(n * 7919 + k) % len(bodies)]
        t0 = time.perf_counter()
        try:
            res = await http.post(url, content=body)
            if res.status_code != 200:
                errors.append(f"{res.status_code} {res.text[:200]}")
        except httpx.HTTPError as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
        latencies.append(time.perf_counter() - t0)
        k += 1


async def run_load(
    url: str, token: str, bodies: list[bytes], clients: int, rate: float, seconds: float
) -> tuple[list[float], list[str], float]:
    latencies: list[float] = []
    errors: list[str] = []
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    async with contextlib.AsyncExitStack() as stack:
        # Every client is made and connected before the clock starts, as a console is before
        # it asks: making one takes milliseconds of this event loop (an SSL context), and 50
        # of them would bunch the first second up. Their first answers are not counted.
        https = [
            await stack.enter_async_context(httpx.AsyncClient(headers=headers, timeout=30))
            for _ in range(clients)
        ]
        for i, http in enumerate(https):
            res = await http.post(url, content=bodies[i % len(bodies)])
            if res.status_code != 200:
                errors.append(f"connecting: {res.status_code} {res.text[:200]}")
        t_start = time.perf_counter()
        await asyncio.gather(
            *(
                client(http, n, clients, rate, url, bodies, seconds, t_start, latencies, errors)
                for n, http in enumerate(https)
            )
        )
        wall = time.perf_counter() - t_start
    return latencies, errors, wall


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--clients", type=int, default=20, help="concurrent consoles (default 20)")
    p.add_argument(
        "--rate", type=float, default=2.0, help="suggestions a second per client (default 2)"
    )
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--store", help="directory of the store to use/keep (default: a temporary one)")
    p.add_argument("--model", choices=["learned", "oracle"], default="learned")
    p.add_argument("--json", action="store_true", help="also print the figures as JSON")
    args = p.parse_args(argv)

    tmp = None if args.store else tempfile.TemporaryDirectory(prefix="tlfd-bench-load-")
    root = Path(args.store or tmp.name)  # type: ignore[union-attr]
    settings = Settings(
        data_dir=root / "data", database_url=f"sqlite:///{root / 'data' / 'tlfd.db'}"
    )
    model_id = prepare_store(settings, args.model)
    _make_active(settings, model_id)  # the model the service warms at start-up
    requests = suggestion_requests(settings, model_id)
    bodies = [json.dumps(r).encode() for r in requests]
    token = admin_token(settings)
    log(
        f"{len(bodies)} distinct child states from the stored sessions (median body "
        f"{int(np.median([len(b) for b in bodies]))} bytes)"
    )

    server = Server(settings, root / "server.log")
    try:
        log(f"service ready (embedder loaded, policy fitted) {server.warm_s:.1f} s after start")
        url = f"{server.url}/api/v1/models/{model_id}/suggest"
        t0 = time.perf_counter()
        first = httpx.post(
            url,
            content=bodies[0],
            timeout=300,
            headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
        )
        first_ms = (time.perf_counter() - t0) * 1000
        if first.status_code != 200:
            log(f"the first suggestion failed: {first.status_code} {first.text[:300]}")
            return 1
        log(f"first suggestion: {first_ms:.0f} ms")
        log(
            f"{args.clients} clients x {args.seconds:.0f} s, {args.rate:g} suggestions a second "
            "each ..."
        )
        # This process learned the model and holds its libraries (torch, the embedder): GC
        # passes over that heap paused the clients for up to ~10 ms, counted as the service's
        # latency. Frozen, a collection only looks at what the load run itself allocates.
        gc.collect()
        gc.freeze()
        load_before = os.getloadavg()[0]
        cpu_before = server.cpu_s()
        latencies, errors, wall = asyncio.run(
            run_load(url, token, bodies, args.clients, args.rate, args.seconds)
        )
        cpu = server.cpu_s() - cpu_before
    finally:
        server.stop()
        if tmp is not None:
            tmp.cleanup()

    ms = np.array(latencies) * 1000
    figures = {
        "clients": args.clients,
        "rate_per_client": args.rate,
        "seconds": args.seconds,
        "model": args.model,
        "requests": len(latencies),
        "errors": len(errors),
        "p50_ms": round(float(np.percentile(ms, 50)), 1) if len(ms) else None,
        "p99_ms": round(float(np.percentile(ms, 99)), 1) if len(ms) else None,
        "max_ms": round(float(ms.max()), 1) if len(ms) else None,
        "throughput_rps": round(len(latencies) / wall, 1),
        "server_cpu_ms_per_request": round(cpu / max(1, len(latencies)) * 1000, 1),
        "first_suggestion_ms": round(first_ms, 1),
        "ready_after_s": round(server.warm_s, 1),
        "load_average_1min": round(load_before, 2),
        "cores": os.cpu_count(),
    }
    print(
        f"load: {figures['clients']} clients x {args.rate:g}/s x {figures['seconds']:.0f} s "
        f"({args.model} model): {figures['requests']} suggestions, {figures['errors']} errors, "
        f"p50 {figures['p50_ms']} ms, p99 {figures['p99_ms']} ms, max {figures['max_ms']} ms, "
        f"{figures['throughput_rps']} req/s (server CPU {figures['server_cpu_ms_per_request']} ms "
        f"a request; load average {figures['load_average_1min']} on {figures['cores']} cores)"
    )
    if args.json:
        print(json.dumps(figures))
    for e in errors[:5]:
        print(f"error: {e}")
    return 1 if errors else 0


def _make_active(settings: Settings, model_id: int) -> None:
    from backend.db.session import session_scope
    from backend.services.models import activate_version, active_version_id

    with session_scope(settings) as db:
        if active_version_id(db) != model_id:
            activate_version(db, model_id, actor="bench")


if __name__ == "__main__":
    sys.exit(main())
