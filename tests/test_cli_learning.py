"""tlfd learn / models / evaluate on a small simulated dataset, as a researcher scripts them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from backend.cli import main


@pytest.fixture(scope="module")
def bundles(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    out = tmp_path_factory.mktemp("bundles")
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--participants",
                "2",
                "--sessions",
                "1",
                "--seed",
                "7",
                "--json",
            ]
        )
        == 0
    )
    return sorted(str(p) for p in out.glob("*.json"))


def test_learn_then_show_the_tree(tmp_path: Path, bundles: list[str], capsys) -> None:
    data = str(tmp_path / "data")
    assert main(["import", *bundles, "--data-dir", data, "--json"]) == 0
    capsys.readouterr()
    assert main(["learn", "--data-dir", data, "--json"]) == 0
    learned = json.loads(capsys.readouterr().out)
    assert learned["n_skills"] >= 2 and learned["n_actions"] > 20
    assert learned["timing_s"]["total"] > 0
    assert main(["models", str(learned["id"]), "--data-dir", data, "--json"]) == 0
    tree = json.loads(capsys.readouterr().out)
    assert len(tree["skills"]) == learned["n_skills"]
    n_actions = sum(len(b["actions"]) for s in tree["skills"] for b in s["behaviors"]) + len(
        tree["pruned_actions"]
    )
    assert n_actions == learned["n_actions"]
    assert all(b["name"] for s in tree["skills"] for b in s["behaviors"])
    assert main(["learn", "NOPE", "--data-dir", data]) == 1
    assert "no session 'NOPE'" in capsys.readouterr().err


def test_evaluate_prints_the_spec_json(tmp_path: Path, bundles: list[str], capsys) -> None:
    decisions = tmp_path / "decisions.jsonl"
    code = main(
        [
            "evaluate",
            "--train",
            bundles[0],
            "--test",
            bundles[1],
            "--json",
            "--decisions",
            str(decisions),
        ]
    )
    assert code == 0
    result = json.loads(capsys.readouterr().out)  # stdout holds the JSON object alone
    assert set(result) >= {
        "segmentation",
        "skills",
        "behaviors",
        "policy",
        "timing_s",
        "provenance",
    }
    for kind in ("all", "gestural", "verbal"):
        for cert in ("all", "certain", "uncertain"):
            cell = result["policy"][kind][cert]
            assert set(cell) == {"accuracy", "n"}
    n = result["policy"]["all"]["all"]["n"]
    assert n > 0 and len(decisions.read_text().splitlines()) == n
    assert (
        main(
            [
                "evaluate",
                "--train",
                bundles[0],
                "--test",
                bundles[1],
                "--preset",
                "paper",
                "--k",
                "1",
            ]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert "Certain" in table or "certain" in table


def test_evaluate_refuses_unannotated_bundles(tmp_path: Path, bundles: list[str], capsys) -> None:
    doc = json.loads(Path(bundles[1]).read_text())
    doc.pop("annotations")
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps(doc))
    assert main(["evaluate", "--train", bundles[0], "--test", str(bare)]) == 1
    assert "has no annotations" in capsys.readouterr().err
