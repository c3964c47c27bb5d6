"""Repair page benchmark: first render and edit latency in headless Chromium, impact job time.

    python benchmarks/bench_repair_page.py [--json] [--runs 5] [--actions 4000]
                                          [--screenshot docs/repair.png]

1. First render of the Repair page on a synthetic model of ``--actions`` actions (paged
   cards), ``--runs`` page loads on a warm server: ``performance.now()`` at the moment the
   tree is drawn (from navigation start), and the draft fetch + draw part of it.
2. Edit latency on that model: key press (H, then Ctrl+Z) to the page's confirmation.
3. Cluster maps: click on a skill's Map to its dots drawn (the server lays out the skill's
   actions), on the large model's first skill and on the learned model's.
4. A model learned by the real pipeline from simulated sessions: a move and a hide from the
   keyboard, then "Measure accuracy" (the impact job: policy accuracy before/after with each
   participant held out) timed from click to result; ``--screenshot`` saves the page then.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.config import Settings  # noqa: E402
from backend.db.migrate import upgrade_to_head  # noqa: E402
from backend.db.session import session_scope  # noqa: E402
from backend.services.models import learn_model  # noqa: E402
from backend.services.sessions import import_demonstrations  # noqa: E402
from backend.services.users import create_user  # noqa: E402
from backend.simulation import simulate_dataset  # noqa: E402
from tests.test_repairs import store_synthetic  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_msg(page, words: str) -> None:  # type: ignore[no-untyped-def]
    page.wait_for_function(
        "w => document.getElementById('repair-msg').textContent.includes(w)", arg=words
    )


def _open_map(page) -> dict[str, int]:  # type: ignore[no-untyped-def]
    """Open the first skill's cluster map: click to drawn dots (ms), and how many."""
    skill = page.get_attribute("#repair-tree section.skill", "data-skill")
    dots = f'.skill-map[data-map-skill="{skill}"] .map-dot'
    t1 = time.perf_counter()
    page.click(f'[data-focus="map-{skill}"]')
    page.wait_for_selector(dots)
    return {"ms": round(1000 * (time.perf_counter() - t1)), "actions": page.locator(dots).count()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--actions", type=int, default=4000)
    ap.add_argument("--participants", type=int, default=2)
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--screenshot", type=Path, default=None)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-repair-"))
    settings = Settings(data_dir=tmp / "data", database_url=f"sqlite:///{tmp / 'store.db'}")
    upgrade_to_head(settings)
    demos = simulate_dataset(
        n_participants=args.participants, n_sessions=args.sessions, random_state=4
    )
    with session_scope(settings) as db:
        import_demonstrations(db, demos, actor="bench")
    t0 = time.perf_counter()
    learned = learn_model(settings, actor="bench", name="simulated")
    learn_s = time.perf_counter() - t0
    large = store_synthetic(settings, args.actions)
    with session_scope(settings) as db:
        create_user(db, "ana", "bench-password", "therapist", actor="bench")

    port = _port()
    env = {
        **os.environ,
        "TLFD_DATA_DIR": str(settings.data_dir),
        "DATABASE_URL": settings.database_url or "",
        "HF_HUB_OFFLINE": "1",
    }
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "uvicorn", "backend.api.main:create_app", "--factory"),
            *("--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"),
        ],
        cwd=REPO,
        env=env,
    )
    base = f"http://127.0.0.1:{port}"
    out: dict[str, object] = {"learned_model": learned.n_actions, "learn_s": round(learn_s, 1)}
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{base}/api/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"{base}/login?next=/repair%3Fmodel%3D{large}")
            page.fill("#login-user", "ana")
            page.fill("#login-password", "bench-password")
            page.click("button[type=submit]")
            page.wait_for_function("window.__repairTimings !== undefined")
            renders, draws = [], []
            for _ in range(args.runs):
                page.goto(f"{base}/repair?model={large}")
                page.wait_for_function("window.__repairTimings !== undefined")
                t = page.evaluate("window.__repairTimings")
                renders.append(t["first_render_ms"])
                draws.append(t["draft_fetch_and_draw_ms"])
            map_ms = {"large model": _open_map(page)}
            first = page.get_attribute("#repair-tree [data-action]", "data-action")
            edits = []
            for key, words in (("h", "Done: hid"), ("Control+z", "Undone")):
                page.focus(f'[data-action="{first}"]')
                t1 = time.perf_counter()
                page.keyboard.press(key)
                _wait_msg(page, words)
                edits.append(round(1000 * (time.perf_counter() - t1)))
            out |= {
                "actions": t["actions"],
                "cards_in_dom": t["cards_in_dom"],
                "first_render_ms": {"median": statistics.median(renders), "all": renders},
                "draft_fetch_and_draw_ms": {"median": statistics.median(draws), "all": draws},
                "edit_key_to_confirmation_ms": {"hide": edits[0], "undo": edits[1]},
            }

            page.goto(f"{base}/repair?model={learned.id}")
            page.wait_for_function("window.__repairTimings !== undefined")
            map_ms["learned model"] = _open_map(page)
            out["map_click_to_dots_ms"] = map_ms
            cards = page.eval_on_selector_all(
                "#repair-tree [data-action]", "els => els.map(e => e.dataset.action)"
            )
            page.focus(f'[data-action="{cards[1]}"]')
            page.keyboard.press("m")
            page.wait_for_selector("dialog.picker[open]")
            page.keyboard.press("ArrowDown")
            page.keyboard.press("Enter")
            _wait_msg(page, "Done: moved")
            page.focus(f'[data-action="{cards[3]}"]')
            page.keyboard.press("h")
            _wait_msg(page, "Done: hid")
            page.click(f'[data-action="{cards[0]}"]')
            page.wait_for_selector("#repair-detail .uplot canvas")
            t1 = time.perf_counter()
            page.click('[data-focus="measure"]')
            page.wait_for_function(
                "['before →', 'not available'].some(w => "
                "document.getElementById('repair-impact').textContent.includes(w))",
                timeout=600_000,
            )
            out["impact_s"] = round(time.perf_counter() - t1, 1)
            out["impact"] = page.text_content("#repair-impact")
            if args.screenshot:
                page.evaluate("document.getElementById('repair-tree').scrollTop = 0")
                page.screenshot(path=str(args.screenshot))
                out["screenshot"] = str(args.screenshot)
            browser.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
