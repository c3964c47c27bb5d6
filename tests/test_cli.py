"""The tlfd CLI: import, list, export, delete; --json prints only JSON; errors exit non-zero."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from backend.cli import main


@pytest.fixture
def data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.delenv("DATABASE_URL", raising=False)
    return tmp_path / "data"


def _write(tmp_path: Path, doc: dict[str, Any], name: str = "s.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_import_list_export_round_trip(tmp_path, data_dir, bundle_doc, capsys) -> None:
    f = _write(tmp_path, bundle_doc)
    assert main(["import", str(f), "--data-dir", str(data_dir), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out[0]["id"] == "S-0001"
    assert main(["list", "--data-dir", str(data_dir), "--json"]) == 0
    assert [s["id"] for s in json.loads(capsys.readouterr().out)] == ["S-0001"]
    assert main(["export", "S-0001", "--data-dir", str(data_dir)]) == 0
    exported = json.loads(capsys.readouterr().out)
    bundle_doc.pop("future_key")
    assert exported == bundle_doc
    out_dir = tmp_path / "out"
    assert (
        main(
            [
                "export",
                "--all",
                "--out",
                str(out_dir),
                "--gzip",
                "--data-dir",
                str(data_dir),
                "--json",
            ]
        )
        == 0
    )
    [written] = json.loads(capsys.readouterr().out)
    assert written.endswith("S-0001.json.gz")
    # the exported file imports back (replace) to the same content
    assert main(["import", written, "--replace", "--data-dir", str(data_dir), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["replaced"] is True


def test_bad_bundle_exits_nonzero_naming_the_place_and_stores_nothing(
    tmp_path, data_dir, bundle_doc, capsys
) -> None:
    good = _write(tmp_path, bundle_doc, "good.json")
    bundle_doc["session"]["id"] = "S-0002"
    bundle_doc["robot_joints"]["frames"][812 % 140] = [1.0] * 11
    bad = _write(tmp_path, bundle_doc, "bad.json")
    assert main(["import", str(good), str(bad), "--data-dir", str(data_dir)]) == 1
    err = capsys.readouterr().err
    assert f"{bad}: robot_joints.frames[112]: expected 12 numbers, got 11" in err
    assert main(["list", "--data-dir", str(data_dir), "--json"]) == 0
    assert (
        json.loads(capsys.readouterr().out) == []
    )  # all or nothing: the good file was not stored either


def test_duplicate_import_and_unknown_session(tmp_path, data_dir, bundle_doc, capsys) -> None:
    f = _write(tmp_path, bundle_doc)
    assert main(["import", str(f), "--data-dir", str(data_dir)]) == 0
    assert main(["import", str(f), "--data-dir", str(data_dir)]) == 1
    assert "already stored" in capsys.readouterr().err
    assert main(["export", "NOPE", "--data-dir", str(data_dir)]) == 1
    assert "no session 'NOPE'" in capsys.readouterr().err
    assert main(["import", str(tmp_path / "missing.json"), "--data-dir", str(data_dir)]) == 1
    assert "no such file" in capsys.readouterr().err
    assert main(["delete", "S-0001", "--data-dir", str(data_dir)]) == 0


def test_console_script_json_stdout_is_json_only(tmp_path, data_dir, bundle_doc) -> None:
    f = _write(tmp_path, bundle_doc)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "backend.cli",
            "import",
            str(f),
            "--json",
            "--data-dir",
            str(data_dir),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)[0]["n_trials"] == 2
