"""The Repair page in headless Chromium (Playwright) against a real server on 127.0.0.1:
reassign by drag-and-drop and by keyboard, hide, delete, undo, rename, a stale edit, save,
use in console; then what the API returns. Also the first render of a 4,000-action model."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.config import Settings
from backend.db.migrate import upgrade_to_head
from backend.db.models import ModelVersion
from backend.db.session import session_scope
from backend.simulation import simulate_dataset
from backend.simulation.config import SimulationConfig
from tests.conftest import make_user
from tests.servers import CHROMIUM, CHROMIUM_ARGS, require_chromium, serve
from tests.test_repairs import store_oracle, store_synthetic

pytestmark = pytest.mark.browser

M = "/api/v1/models"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A store with an oracle model (2 simulated sessions) and a 4,000-action model, a
    therapist, and `uvicorn` serving it on 127.0.0.1 (stopped by its own PID)."""
    require_chromium()
    tmp = tmp_path_factory.mktemp("repair-browser")
    settings = Settings(data_dir=tmp / "data", database_url=f"sqlite:///{tmp / 'store.db'}")
    upgrade_to_head(settings)
    config = SimulationConfig(skills=("emotion_happy", "imitation_wave", "manding"))
    demos = simulate_dataset(
        n_participants=2, n_sessions=1, n_trials=4, random_state=1, config=config
    )
    small = store_oracle(settings, demos)
    large = store_synthetic(settings, 4000)
    token = make_user(settings, "ana", "therapist")
    make_user(settings, "rita", "researcher")
    with serve(settings) as base:
        api = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"})
        yield {"base": base, "small": small, "large": large, "api": api, "settings": settings}
        api.close()


@pytest.fixture(scope="module")
def browser(server: dict[str, Any]) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def _new_page(browser: Any) -> tuple[Any, Any, list[str]]:
    """A 1280x800 page in a browser context of its own, and the page errors it reports."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    return ctx, page, errors


def _login(page: Any, base: str, model: int, user: str = "ana") -> None:
    page.goto(f"{base}/login?next=/repair%3Fmodel%3D{model}")
    page.fill("#login-user", user)
    page.fill("#login-password", f"password-{user}")
    page.click("button[type=submit]")
    page.wait_for_selector("#repair-tree [data-action]")


def _draft(api: httpx.Client, model: int) -> dict[str, Any]:
    res = api.get(f"{M}/{model}/draft")
    assert res.status_code == 200, res.text
    return res.json()


def _where(view: dict, action: int) -> int | None:
    for s in view["skills"]:
        for b in s["behaviors"]:
            if action in b["actions"]:
                return b["id"]
    return None


def _name(view: dict, behavior: int) -> str:
    return next(b["name"] for s in view["skills"] for b in s["behaviors"] if b["id"] == behavior)


def _msg(page: Any, words: str) -> str:
    page.wait_for_function(
        "w => document.getElementById('repair-msg').textContent.includes(w)", arg=words
    )
    return page.text_content("#repair-msg")


def test_repair_page_end_to_end(server: dict[str, Any], browser: Any, tmp_path: Path) -> None:
    api, mid = server["api"], server["small"]
    ctx, page, errors = _new_page(browser)
    _login(page, server["base"], mid)
    print(f"\nfirst page on a fresh server: {json.dumps(page.evaluate('window.__repairTimings'))}")
    view = _draft(api, mid)
    behaviors = [b for s in view["skills"] for b in s["behaviors"]]
    src = next(b for b in behaviors if b["n_actions"] >= 4)
    dst = next(b for b in behaviors if b["id"] != src["id"])
    a_drag, a_hide, a_del, a_key = src["actions"][:4]

    # drag-and-drop an action card onto another behavior
    page.drag_and_drop(f'[data-action="{a_drag}"]', f'section[data-behavior="{dst["id"]}"]')
    _msg(page, "Done: moved action")
    assert _where(_draft(api, mid), a_drag) == dst["id"]

    # keyboard: hide, delete, then undo the delete with Ctrl+Z
    page.focus(f'[data-action="{a_hide}"]')
    page.keyboard.press("h")
    _msg(page, "Done: hid action")
    page.focus(f'[data-action="{a_del}"]')
    page.keyboard.press("Delete")
    _msg(page, "Done: deleted action")
    # the keyboard stays in the list: focus is on the card that followed the deleted one
    assert page.evaluate("document.activeElement.dataset.action") not in (None, str(a_del))
    view = _draft(api, mid)
    assert view["actions"][a_hide]["hidden"] and a_del in view["deleted_actions"]
    page.keyboard.press("Control+z")
    _msg(page, "Undone: deleted action")
    view = _draft(api, mid)
    assert a_del not in view["deleted_actions"] and view["draft"]["can_redo"]

    # keyboard/menu path: M opens a searchable list of behaviors
    page.focus(f'[data-action="{a_key}"]')
    page.keyboard.press("m")
    page.wait_for_selector("dialog.picker[open]")
    page.keyboard.type(dst["name"][:6])
    page.keyboard.press("ArrowDown")
    page.keyboard.press("Enter")
    _msg(page, "Done: moved action")
    assert _where(_draft(api, mid), a_key) == dst["id"]

    # rename a behavior in place
    page.click(f'[data-focus="rename-behavior-{src["id"]}"]')
    page.fill(f"#behavior-name-{src['id']} input", "Praise")
    page.keyboard.press("Enter")
    _msg(page, "renamed behavior")
    assert (
        next(b for s in _draft(api, mid)["skills"] for b in s["behaviors"] if b["id"] == src["id"])[
            "name"
        ]
        == "Praise"
    )

    # split: select two cards with X, then "Split off 2 selected"; merge them back by the picker
    pair = [a for a in _draft(api, mid)["skills"][0]["behaviors"][0]["actions"]][:2]
    home = _where(_draft(api, mid), pair[0])
    for a in pair:
        page.focus(f'[data-action="{a}"]')
        page.keyboard.press("x")
    page.click(f'[data-focus="split-{home}"]')
    _msg(page, "Done: split 2 action(s)")
    split_off = _where(_draft(api, mid), pair[0])
    assert split_off != home and _where(_draft(api, mid), pair[1]) == split_off
    page.click(f'[data-focus="merge-{home}"]')
    page.wait_for_selector("dialog.picker[open]")
    page.click(f'dialog.picker li:has-text("{_name(_draft(api, mid), split_off)}")')
    _msg(page, "Done: merged")
    assert {_where(_draft(api, mid), a) for a in pair} == {home}

    # the selected action's details: a uPlot chart and the replay button
    page.click(f'[data-action="{a_drag}"]')
    page.wait_for_selector("#repair-detail .uplot canvas")
    page.click('[data-focus="detail-replay"]')
    _msg(page, "Robot view not running")
    # the cluster map of the skill the moved action is in, drawn beside its behaviors
    home_skill = next(
        s["id"]
        for s in _draft(api, mid)["skills"]
        if any(a_drag in b["actions"] for b in s["behaviors"])
    )
    page.click(f'[data-focus="map-{home_skill}"]')
    page.wait_for_selector(f'.skill-map[data-map-skill="{home_skill}"] .map-dot.is-selected')
    page.evaluate(
        "s => { const t = document.getElementById('repair-tree'); t.scrollTop ="
        " t.querySelector(`section.skill[data-skill='${s}']`).offsetTop - t.offsetTop; }",
        home_skill,
    )
    # TLFD_REPAIR_SCREENSHOT=docs/repair.png refreshes the README's picture
    page.screenshot(path=os.environ.get("TLFD_REPAIR_SCREENSHOT") or str(tmp_path / "repair.png"))

    # someone else changes the draft behind the page: the page's next edit is refused, explained
    rev = _draft(api, mid)["draft"]["revision"]
    other = next(a for a in dst["actions"] if a not in (a_drag, a_key))
    assert (
        api.post(
            f"{M}/{mid}/draft/ops", json={"revision": rev, "op": {"type": "hide", "action": other}}
        ).status_code
        == 200
    )
    page.focus(f'[data-action="{src["actions"][4] if len(src["actions"]) > 4 else a_hide}"]')
    page.keyboard.press("Delete")
    text = _msg(page, "changed since you loaded it")
    assert "nothing was changed" in text
    view = _draft(api, mid)
    assert view["draft"]["revision"] == rev + 1  # only the other edit landed
    # after the refusal the page shows the current draft, so the same edit now works
    page.wait_for_selector(f'[data-action="{other}"] .tag')
    page.keyboard.press("Delete")
    _msg(page, "Done: deleted action")

    # save as a new version, then make it the console's
    page.click('[data-focus="save"]')
    text = _msg(page, "Saved as version 2")
    models = api.get(M).json()
    new = next(m for m in models if m["parent_id"] == mid)
    assert (new["version"], new["kind"]) == (2, "repaired") and not new["active"]
    page.click('[data-focus="use"]')
    _msg(page, "The console now uses version 2")
    assert next(m for m in api.get(M).json() if m["id"] == new["id"])["active"]
    tree = api.get(f"{M}/{new['id']}").json()
    by_id = {a["id"]: (b, a) for s in tree["skills"] for b in s["behaviors"] for a in b["actions"]}
    assert by_id[a_drag][0]["id"] == dst["id"] and by_id[a_key][0]["id"] == dst["id"]
    assert by_id[a_hide][1]["hidden"] and not by_id[a_del][1]["deleted"]
    assert (
        next(b for s in tree["skills"] for b in s["behaviors"] if b["id"] == src["id"])["name"]
        == "Praise"
    )
    # the audit trail names the therapist who did it
    page.click("#repair-audit summary")
    page.wait_for_selector("#repair-audit li strong")
    assert "ana" in page.text_content("#repair-audit")

    # a second therapist's draft of version 1: its save is refused, nothing is lost, re-base
    assert api.post(f"{M}/{mid}/drafts").status_code == 201
    op = {"type": "hide", "action": a_del}
    assert api.post(f"{M}/{mid}/draft/ops", json={"revision": 0, "op": op}).status_code == 200
    page.goto(f"{server['base']}/repair?model={mid}")
    page.wait_for_selector(".stale:not([hidden])")
    page.click('[data-focus="save"]')
    text = _msg(page, "newer version 2")
    assert "draft is kept" in text
    assert _draft(api, mid)["draft"]["n_ops"] == 1
    page.click('[data-focus="rebase"]')
    _msg(page, "Re-based onto the newer version: 1 change(s) kept")
    assert _draft(api, new["id"])["actions"][a_del]["hidden"]
    assert page.evaluate("new URLSearchParams(location.search).get('model')") == str(new["id"])
    assert not errors, errors
    ctx.close()


def test_learning_a_new_version_from_the_page(server: dict[str, Any], browser: Any) -> None:
    """A therapist who knows how many skills were taught learns a model in the browser: the
    job's progress shows, then the new version opens; a bad count is refused before any job."""
    api = server["api"]
    before = {m["id"] for m in api.get(M).json()}
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    _login(page, server["base"], server["small"])
    page.click("#repair-learn summary")
    page.fill("#learn-skills", "0")
    page.click("#learn-start")
    assert "whole number of at least 1" in page.text_content("#learn-status")
    assert {m["id"] for m in api.get(M).json()} == before

    page.select_option("#learn-preset", "default")
    page.fill("#learn-skills", "3")
    page.fill("#learn-name", "three skills, from the page")
    page.click("#learn-start")
    page.wait_for_function(
        "document.getElementById('learn-status').textContent.includes('learned')",
        timeout=120_000,
    )
    status = page.text_content("#learn-status")
    new = [m for m in api.get(M).json() if m["id"] not in before]
    assert len(new) == 1, new
    model = new[0]
    assert f"Model #{model['id']} learned: 3 skills" in status, status
    assert model["name"] == "three skills, from the page" and model["n_skills"] == 3
    assert model["params"]["n_skills"] == 3 and model["params"]["skill_cut"] == "n_clusters"
    # the new version is the one the page now shows
    page.wait_for_function(f"new URLSearchParams(location.search).get('model') === '{model['id']}'")
    page.wait_for_selector("#repair-tree [data-action]")
    assert page.locator("#repair-model").input_value() == str(model["id"])
    # its policy accuracy before/after the (empty) draft, measured as a job too
    page.click('[data-focus="measure"]')
    page.wait_for_function(
        "document.getElementById('repair-impact').textContent.includes('before →')",
        timeout=120_000,
    )
    assert "decisions" in page.text_content("#repair-impact")
    assert not errors, errors
    page.close()


def test_first_render_of_4000_actions(server: dict[str, Any], browser: Any, tmp_path: Path) -> None:
    ctx, page, _ = _new_page(browser)
    _login(page, server["base"], server["small"])  # log in once, then open the big model
    ctx.tracing.start(screenshots=False, snapshots=False)
    page.goto(f"{server['base']}/repair?model={server['large']}")
    page.wait_for_function("window.__repairTimings !== undefined")
    timings = page.evaluate("window.__repairTimings")
    marks = page.evaluate(
        "performance.getEntriesByName('repair-first-render').map(e => Math.round(e.startTime))"
    )
    ctx.tracing.stop(path=str(tmp_path / "trace.zip"))
    print(f"\n4000-action model, first render in the browser: {json.dumps(timings)}; mark {marks}")
    assert timings["actions"] == 4000
    # paged lists: only a page of cards per behavior is in the DOM
    assert 0 < timings["cards_in_dom"] <= 48 * 12
    # the page still answers: a keyboard hide lands
    first = page.get_attribute("#repair-tree [data-action]", "data-action")
    page.focus(f'[data-action="{first}"]')
    t0 = time.perf_counter()
    page.keyboard.press("h")
    _msg(page, "Done: hid action")
    print(f"hide on the 4000-action model, key to message: {time.perf_counter() - t0:.2f}s")
    ctx.close()


def test_a_researcher_reads_the_model_but_cannot_repair_it(
    server: dict[str, Any], browser: Any
) -> None:
    api, mid = server["api"], server["large"]
    ctx, page, _ = _new_page(browser)
    _login(page, server["base"], mid, user="rita")
    _msg(page, "Read only")
    assert page.locator("#repair-tree [data-focus^=rename]").count() == 0
    assert page.is_disabled('[data-focus="save"]')
    before = api.get(f"{M}/{mid}").json()
    first = page.get_attribute("#repair-tree [data-action]", "data-action")
    page.focus(f'[data-action="{first}"]')
    page.keyboard.press("h")
    _msg(page, "repairing a model is for therapists")
    page.keyboard.press("Enter")
    page.wait_for_selector("#repair-detail .uplot canvas")
    assert api.get(f"{M}/{mid}").json() == before
    ctx.close()


def test_a_skills_cluster_map_shows_its_actions_by_behavior(
    server: dict[str, Any], browser: Any
) -> None:
    api, mid = server["api"], server["small"]
    ctx, page, errors = _new_page(browser)
    _login(page, server["base"], mid)
    shown = int(page.evaluate("new URLSearchParams(location.search).get('model')"))
    res = api.get(f"{M}/{shown}/draft")
    view = res.json() if res.status_code == 200 else api.get(f"{M}/{shown}").json()
    skill = max(view["skills"], key=lambda s: len(s["behaviors"]))
    members = [a for b in skill["behaviors"] for a in b["actions"]]
    page.click(f'[data-focus="map-{skill["id"]}"]')
    dots = f'.skill-map[data-map-skill="{skill["id"]}"] .map-dot'
    page.wait_for_selector(dots)
    assert page.locator(dots).count() == len(members)
    legend = page.locator(f'.skill-map[data-map-skill="{skill["id"]}"] .map-legend li')
    assert legend.count() == len(skill["behaviors"])
    # one colour per behavior, as the legend says
    colours = page.eval_on_selector_all(
        dots,
        "els => els.map(e => [e.dataset.mapAction, e.getAttribute('stroke') === '#fff' ? e.getAttribute('fill') : e.getAttribute('stroke')])",
    )
    behavior_of = {a: b["id"] for b in skill["behaviors"] for a in b["actions"]}
    by_behavior: dict[int, set[str]] = {}
    for action, colour in colours:
        by_behavior.setdefault(behavior_of[int(action)], set()).add(colour)
    assert all(len(c) == 1 for c in by_behavior.values())
    assert len({next(iter(c)) for c in by_behavior.values()}) == len(by_behavior)
    # clicking a dot opens that action, and marks it on the map
    first = page.locator(dots).first
    action = first.get_attribute("data-map-action")
    first.click()
    page.wait_for_function(
        "a => document.getElementById('repair-detail').textContent.includes('Action ' + a)",
        arg=action,
    )
    assert "is-selected" in (
        page.locator(f'[data-map-action="{action}"]').get_attribute("class") or ""
    )
    # and lines join it to its nearest actions, as the map's distances say
    layout = api.get(f"{M}/{shown}/skills/{skill['id']}/map").json()
    nearest = next(p["nearest"] for p in layout["points"] if p["action"] == int(action))
    linked = page.eval_on_selector_all(".map-link", "els => els.map(e => e.dataset.linkTo)")
    assert sorted(map(int, linked)) == sorted(n["action"] for n in nearest) and nearest
    page.click(f'[data-focus="map-{skill["id"]}"]')
    page.wait_for_selector(".skill-map", state="detached")
    assert not errors, errors
    ctx.close()


def test_what_learning_warned_shows_above_the_tree(server: dict[str, Any], browser: Any) -> None:
    """A model learning warned about says so above its tree (the first warning in the box's
    summary, the others listed in it); one without warnings shows no such box."""
    warned = [
        "all 8 trials were learned as one skill: no split of them into skills was substantial.",
        "trial S-P01-1#2: only one action found",
    ]
    with session_scope(server["settings"]) as db:
        row = db.get(ModelVersion, server["small"])
        assert row is not None
        kept, row.warnings = list(row.warnings), warned
    ctx, page, errors = _new_page(browser)
    try:
        _login(page, server["base"], server["small"])
        box = page.locator("#model-warnings")
        box.wait_for(state="visible")
        assert (
            box.locator("summary")
            .text_content()
            .startswith("Learning warned 2 times: all 8 trials were learned as one skill")
        )
        box.locator("summary").click()
        assert box.locator("li").all_text_contents() == warned[1:]
        page.select_option("#repair-model", str(server["large"]))
        page.wait_for_function(
            f"new URLSearchParams(location.search).get('model') === '{server['large']}'"
        )
        box.wait_for(state="hidden")
        assert not errors, errors
    finally:
        ctx.close()
        with session_scope(server["settings"]) as db:
            row = db.get(ModelVersion, server["small"])
            assert row is not None
            row.warnings = kept
