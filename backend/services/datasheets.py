"""The therapist's data sheet: per participant, per live session and skill, the trials, how
many were right at the first try, prompted, or needed an error correction (DTT's usual
record), from what the robot performed and the wizard's buttons."""

from __future__ import annotations

import csv
import io
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db.live_models import LiveSession
from backend.services.participants import ParticipantNotFoundError

DATASHEET_COLUMNS = (
    "participant", "live_session", "date", "mode", "skill", "trials",
    "correct_first_try", "prompted", "error_corrections",
)  # fmt: skip


def score_trial(trial: dict[str, Any]) -> dict[str, int]:
    """One trial's line of the data sheet, from what the robot performed and the buttons.

    * error corrections: times the trial's S^D was performed again after the first (the DTT
      error correction repeats the S^D, then prompts);
    * correct at first try: exactly one behavior followed the S^D (the consequence, praise or
      a reward) before End, with no prompt-level press and no correction;
    * prompted: any prompt-level press, or more than one behavior after the S^D (the child
      needed another go) -- in Record mode, where behaviors are not known, only the presses.
    """
    history = list(trial.get("history") or [])
    sd = trial.get("sd_behavior")
    after = history[1:]
    corrections = sum(1 for b in after if b == sd) if sd is not None else 0
    pressed = bool(trial.get("prompt_levels"))
    first = len(after) == 1 and not pressed and corrections == 0
    prompted = pressed or len(after) > 1
    return {
        "trials": 1,
        "correct_first_try": int(first),
        "prompted": int(prompted and not first),
        "error_corrections": corrections,
    }


def datasheet(db: Session, participant: str) -> dict[str, Any]:
    """The therapist's data sheet of one child over their live sessions (oldest first)."""
    rows = list(
        db.scalars(
            select(LiveSession)
            .where(LiveSession.participant == participant)
            .order_by(LiveSession.created_at, LiveSession.id)
        )
    )
    if not rows:
        raise ParticipantNotFoundError(participant)
    sessions: list[dict[str, Any]] = []
    totals: dict[str, dict[str, int]] = {}
    for row in rows:
        state = row.state or {}
        trials = list(state.get("trials", []))
        if state.get("trial"):
            trials.append(state["trial"])
        per_skill: dict[str, dict[str, int]] = {}
        for t in trials:
            name = t.get("skill_name") or "(not chosen)"
            score = score_trial(t)
            line = per_skill.setdefault(name, dict.fromkeys(DATASHEET_COLUMNS[5:], 0))
            tot = totals.setdefault(name, dict.fromkeys(DATASHEET_COLUMNS[5:], 0))
            for k, v in score.items():
                line[k] += v
                tot[k] += v
        sessions.append(
            {
                "live_session": row.id,
                "session_id": row.stored_session_key,
                "date": row.created_at.date().isoformat(),
                "mode": row.mode,
                "status": row.status,
                "skills": [
                    {
                        "skill": k,
                        **v,
                        "correct_first_share": round(v["correct_first_try"] / v["trials"], 3),
                    }
                    for k, v in sorted(per_skill.items())
                ],
            }
        )
    trend = {
        name: [
            next((s2["correct_first_share"] for s2 in s["skills"] if s2["skill"] == name), None)
            for s in sessions
        ]
        for name in sorted(totals)
    }
    return {
        "participant": participant,
        "derivation": score_trial.__doc__.strip() if score_trial.__doc__ else "",
        "skills": [{"skill": k, **v} for k, v in sorted(totals.items())],
        "sessions": sessions,
        "trend": trend,
    }


def datasheet_csv(sheet: dict[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(DATASHEET_COLUMNS)
    for s in sheet["sessions"]:
        for line in s["skills"]:
            w.writerow(
                [sheet["participant"], s["live_session"], s["date"], s["mode"], line["skill"],
                 line["trials"], line["correct_first_try"], line["prompted"], line["error_corrections"]]
            )  # fmt: skip
    return buf.getvalue()
