"""Streaming: a participant's phrase arriving -> the suggestions that use it, in a live session.

    python benchmarks/bench_streaming.py [--n 20] [--json] [--words]

An assisted live session on the sandbox store (simulated sessions + their annotated model,
``backend.live.sandbox``), driven as the console and a speech recogniser drive it: the
console WebSocket (``/api/v1/live/{id}/console``) starts each trial; once the robot's S^D has
ended, one participant phrase is sent on the participant stream WebSocket
(``/api/v1/live/{id}/stream/participant``, protocol ``tlfd.live/1``, unstamped so the server
stamps its arrival); the console then waits for the pushed states: the first whose pending
suggestion was computed with that phrase (provisional: the participant may still add to the
response), then the one that makes a suggestion final. Each is checked against the store: its
stored state (``suggestions.state``) names the phrase. Half the phrases are ones the model was
fitted on (already embedded), half new wordings (embedded when they arrive). Per trial:

* ``embedded``: phrase sent -> the console's echo of it, which the server pushes after the
  phrase is embedded and in the state window (embedding happens on arrival, not at suggestion);
* ``to_first``: phrase sent -> the first suggestion using it pushed to the console (issue #4's
  target, <= 50 ms): the loop asks the policy the moment a phrase arrives; also apart for the
  known wordings (``to_first_known``) and the new ones, whose embedding is on that path
  (``to_first_new``);
* ``to_final``: phrase sent -> the push that makes a suggestion using it final: the response
  is over once the participant has been quiet for ``QUIET_S`` (``backend.services.live``), so
  a second phrase or a gesture still counts; auto-accept waits for this one;
* ``held``: of ``to_final``, the quiet rule's wait, from the server's own stamps (the
  response's last moment + ``QUIET_S`` - the phrase's arrival).

``--words`` sends each phrase as a word-level recogniser reports it: word by word, each
stamped ``WORD_GAP_S`` after the one before and sent as it ends, each waited on until its own
provisional suggestion is pushed. The server joins the words into one utterance
(``LiveRuntime.hear``) and embeds the joined text, always a new one, so the last word's
latencies carry an embedding; they are timed from the last word, and the stored state must
name the whole phrase.

``final_same`` counts the trials whose final suggestion is the provisional one itself (nothing
was heard since, so the console's view did not change; a new suggestion otherwise).

The service runs in this process (Starlette's TestClient, as ``bench_console.py``): no robot
bridge, so the robot's actions end on their own clock.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastapi.testclient import TestClient

from backend.api.main import create_app
from backend.config import Settings
from backend.db.models import SuggestionRecord
from backend.db.session import session_scope
from backend.live.sandbox import store_sandbox
from backend.services.live import QUIET_S
from backend.services.users import create_token, create_user
from benchmarks.latency import latency_summary

# New wordings (never in the fitted sessions): embedded when they arrive.
NEW_WORDS = ("a cow says moo", "i want the ball please", "bye bye", "it is a cow", "more please")


def _cmd(ws: Any, kind: str, **kw: Any) -> None:
    ws.send_json(
        {"type": "command", "command_id": uuid.uuid4().hex, "command": {"kind": kind, **kw}}
    )


def _known_phrases(settings: Settings) -> list[str]:
    """The children's phrases of the stored sessions (the fitted policy embedded them)."""
    from sqlalchemy import select

    from backend.db.models import PhraseRow

    with session_scope(settings) as db:
        texts = db.scalars(select(PhraseRow.text).where(PhraseRow.speaker == "child")).all()
    return sorted(set(texts))[:20] or ["cow"]


# A word-level recogniser (``--words``): each word lasts WORD_S, the next starts WORD_GAP_S later.
WORD_S = 0.15
WORD_GAP_S = 0.1


def run(n: int, *, words: bool = False) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="bench-streaming-"))
    settings = Settings(data_dir=tmp, database_url=f"sqlite:///{tmp / 'store.db'}")
    store_sandbox(settings)
    known = _known_phrases(settings)
    with session_scope(settings) as db:
        user = create_user(
            db, f"bench-{uuid.uuid4().hex[:6]}", "bench-password", "wizard", actor="bench"
        )
        _, token = create_token(db, user, "bench", actor="bench")
    samples: dict[str, list[float]] = {
        "embedded": [],
        "to_first": [],
        "to_first_known": [],
        "to_first_new": [],
        "to_final": [],
        "held": [],
    }
    used = same = joined = 0
    app = create_app(settings)
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as c:
        # A long response window: the suggestion comes when the response is over, not at a deadline.
        live = c.post(
            "/api/v1/live", json={"participant": "BENCH", "response_window_s": 20.0}
        ).json()
        lid = live["id"]
        with (
            c.websocket_connect(f"/api/v1/live/{lid}/console") as ws,
            c.websocket_connect(f"/api/v1/live/{lid}/stream/participant") as stream,
        ):
            ws.receive_json()
            for i in range(n):
                _cmd(ws, "new_trial")
                while True:  # the robot performs the S^D; the response window opens
                    msg = ws.receive_json()
                    if msg["type"] == "state" and msg["state"]["phase"] == "waiting":
                        state = msg["state"]
                        break
                clock = c.get(f"/api/v1/live/{lid}").json()["clock_s"]
                time.sleep(max(0.0, state["last_action"]["t_end"] - clock) + 0.1)
                new_wording = i % 2 == 1
                text = f"{NEW_WORDS[i % 5]} {i}" if new_wording else known[i % len(known)]
                seen: set[str] = set()
                last_word = text
                if words:
                    # a word-level recogniser: each word sent as it ends, stamped WORD_GAP_S
                    # after the one before; the server joins them into one utterance
                    *head, last_word = text.split()
                    offset = c.get(f"/api/v1/live/{lid}").json()["clock_s"] - time.perf_counter()
                    start = time.perf_counter() + offset
                    for w in head:
                        end = start + WORD_S
                        time.sleep(max(0.0, end - offset - time.perf_counter()))
                        stream.send_json({"type": "phrase", "start": start, "end": end, "text": w})
                        while True:  # its provisional suggestion, before the next word
                            msg = ws.receive_json()
                            if msg["type"] == "state" and msg["state"]["pending"] is not None:
                                sid = msg["state"]["pending"]["suggestion_id"]
                                if sid not in seen:
                                    seen.add(sid)
                                    break
                        start = end + WORD_GAP_S
                    end = start + WORD_S
                    time.sleep(max(0.0, end - offset - time.perf_counter()))
                    phrase = {"type": "phrase", "start": start, "end": end}
                    joined += bool(head)
                else:
                    phrase = {"type": "phrase"}  # unstamped: the server stamps its arrival
                t0 = time.perf_counter()
                stream.send_json({**phrase, "text": last_word})
                echoed = first = None
                while True:
                    msg = ws.receive_json()
                    now = time.perf_counter()
                    if msg["type"] == "phrase" and msg["phrase"]["text"] == last_word:
                        echoed = now
                    if msg["type"] != "state" or msg["state"]["pending"] is None:
                        continue
                    if msg["state"]["pending"]["suggestion_id"] in seen:
                        continue  # made before the last word arrived
                    if first is None:
                        first = (now, msg["state"])
                    if msg["state"]["pending_final"]:
                        final = (now, msg["state"])
                        break
                for _, st in (first, final):
                    sid = st["pending"]["suggestion_id"]
                    with session_scope(settings) as db:
                        rec = db.get(SuggestionRecord, sid)
                        phrases = rec.state["phrases"] if rec is not None else []
                    if text not in phrases:
                        raise SystemExit(f"trial {i}: suggestion {sid} was made without {text!r}")
                used += 1
                same += first[1]["pending"]["suggestion_id"] == final[1]["pending"]["suggestion_id"]
                # Server stamps (session seconds): the phrase's end is its arrival; the response
                # is over QUIET_S after its last moment.
                resp = final[1]["response"]
                held = (resp["last_t"] + QUIET_S) - resp["first_t"]
                samples["embedded"].append((echoed - t0) * 1000 if echoed else float("nan"))
                samples["to_first"].append((first[0] - t0) * 1000)
                samples["to_first_new" if new_wording else "to_first_known"].append(
                    samples["to_first"][-1]
                )
                samples["to_final"].append((final[0] - t0) * 1000)
                samples["held"].append(held * 1000)
                print(
                    f"  {i + 1}/{n} {text!r}: embedded {samples['embedded'][-1]:.1f} ms, "
                    f"first suggestion {samples['to_first'][-1]:.1f} ms, "
                    f"final {samples['to_final'][-1]:.1f} ms (held {held * 1000:.0f} ms)",
                    file=sys.stderr,
                )
            _cmd(ws, "end")
    return {
        "trials": n,
        "suggestions_using_the_phrase": used,
        "final_same": same,
        "words": words,
        "joined": joined,
        "quiet_s": QUIET_S,
        **{k: latency_summary(v) for k, v in samples.items()},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="trials (one phrase each)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--words",
        action="store_true",
        help="send each phrase word by word (a word-level recogniser); timed from the last word",
    )
    args = ap.parse_args()
    out = run(args.n, words=args.words)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"streaming: {out['suggestions_using_the_phrase']}/{out['trials']} trials' first and "
        f"final suggestions used the phrase just sent; {out['final_same']} final ones were the "
        f"first itself (quiet rule {out['quiet_s']:g} s)"
    )
    if out["words"]:
        print(
            f"word by word: {out['joined']} phrases of more than one word, each joined from its "
            "words on arrival; latencies from the last word"
        )
    print(f"{'latency':<16}{'n':>4}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}")
    for k in ("embedded", "to_first", "to_first_known", "to_first_new", "to_final", "held"):
        r = out[k]
        print(f"{k:<16}{r['n']:>4}{r['p50_ms']:>10.2f}{r['p95_ms']:>10.2f}{r['max_ms']:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
