"""``tlfd``: the command line. Every command calls the same service functions as the REST API.

With ``--json`` a command prints only JSON on standard output; progress and messages go to
standard error. A command that fails prints what is wrong and where, and exits non-zero.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

from backend.config import Settings, get_settings

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2


class CliError(Exception):
    """An error the user can act on: printed as one line, exit status 1."""


def _out(args: argparse.Namespace, payload: Any, text: Callable[[], str] | str) -> None:
    if args.json:
        json.dump(payload, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        print(text() if callable(text) else text)


def _note(msg: str) -> None:
    print(msg, file=sys.stderr)


def _progress(total: int, desc: str) -> Any:  # a tqdm bar (tqdm has no type hints)
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        file=sys.stderr,
        unit="session",
        disable=total <= 1 and not sys.stderr.isatty(),
    )


def _migrate(settings: Settings) -> None:
    from backend.db.migrate import upgrade_to_head

    upgrade_to_head(settings)


# --------------------------------------------------------------------------- sessions


def cmd_import(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.demonstrations import BundleError, read_bundle
    from backend.services.sessions import import_demonstrations

    _migrate(settings)
    demos = []
    # Validate every file before storing any: one invocation is all or nothing.
    with _progress(len(args.files), "validate") as bar:
        for f in args.files:
            try:
                demos.append(read_bundle(f, max_bytes=settings.max_upload_bytes))
            except FileNotFoundError:
                raise CliError(f"{f}: no such file") from None
            except BundleError as exc:
                raise CliError(f"{f}: {exc}") from None
            bar.update()
    ids = [d.session.id for d in demos]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise CliError(f"the same session id appears in more than one file: {', '.join(dupes)}")
    with session_scope(settings) as db:
        stored = import_demonstrations(db, demos, replace=args.replace, actor=settings.local_user)
    rows = [asdict(s) for s in stored]
    _out(
        args, rows, lambda: "\n".join(f"imported {r['id']} ({r['n_trials']} trials)" for r in rows)
    )
    return EXIT_OK


def cmd_list(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.services.sessions import list_sessions

    _migrate(settings)
    with session_scope(settings) as db:
        rows = [asdict(s) for s in list_sessions(db, participant=args.participant)]

    def table() -> str:
        if not rows:
            return "no sessions stored (tlfd import FILE, or tlfd demo)"
        head = (
            f"{'session':<16} {'participant':<12} {'wizard':<8} {'trials':>6} {'min':>6} annotated"
        )
        lines = [head] + [
            f"{r['id']:<16} {r['participant']:<12} {r['wizard']:<8} {r['n_trials']:>6} "
            f"{r['duration_s'] / 60:>6.1f} {'yes' if r['has_annotations'] else 'no'}"
            for r in rows
        ]
        return "\n".join(lines)

    _out(args, rows, table)
    return EXIT_OK


def cmd_export(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.demonstrations import encode_bundle, write_bundle
    from backend.services.sessions import load_demonstration, session_ids

    _migrate(settings)
    with session_scope(settings) as db:
        keys = session_ids(db) if args.all else args.sessions
        if not keys:
            raise CliError("name the sessions to export, or pass --all")
        if args.out is None:
            if len(keys) != 1:
                raise CliError("exporting several sessions needs --out DIR")
            demo = load_demonstration(db, keys[0], include_annotations=not args.no_annotations)
            sys.stdout.buffer.write(encode_bundle(demo))
            sys.stdout.buffer.write(b"\n")
            return EXIT_OK
        out = Path(args.out)
        single_file = len(keys) == 1 and out.name.endswith((".json", ".json.gz"))
        written = []
        with _progress(len(keys), "export") as bar:
            for key in keys:
                demo = load_demonstration(db, key, include_annotations=not args.no_annotations)
                target = out if single_file else out / f"{key}.json{'.gz' if args.gzip else ''}"
                written.append(str(write_bundle(demo, target)))
                bar.update()
    _out(args, written, lambda: "\n".join(f"wrote {w}" for w in written))
    return EXIT_OK


def cmd_delete(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.services.sessions import delete_session

    _migrate(settings)
    with session_scope(settings) as db:
        for key in args.sessions:
            delete_session(db, key, actor=settings.local_user)
    _out(args, {"deleted": args.sessions}, f"deleted {', '.join(args.sessions)}")
    return EXIT_OK


def cmd_simulate(args: argparse.Namespace, settings: Settings) -> int:
    from backend.simulation import write_dataset
    from backend.simulation.__main__ import dataset_from_args

    demos = dataset_from_args(args)
    paths = [str(p) for p in write_dataset(Path(args.out), demos, gzip=args.gzip)]
    _out(args, paths, lambda: f"wrote {len(paths)} sessions to {args.out}")
    return EXIT_OK


def ensure_bundled_dataset(settings: Settings, *, random_state: int = 0) -> int:
    """Import the bundled simulated dataset (paper-sized, seeded) unless sessions are stored."""
    from backend.db.session import session_scope
    from backend.services.sessions import import_demonstrations, session_ids
    from backend.simulation import simulate_dataset

    with session_scope(settings) as db:
        if session_ids(db):
            return 0
        _note(
            "importing the bundled simulated dataset (4 participants x 4 sessions x 9 trials) ..."
        )
        demos = simulate_dataset(random_state=random_state)
        import_demonstrations(db, demos, actor=settings.local_user)
        return len(demos)


# --------------------------------------------------------------------------- models


def ensure_demo_model(settings: Settings) -> int | None:
    """Learn a model from the stored sessions (default preset) and make it the console's,
    unless a model is stored: the demo's console can suggest from its first trial."""
    from backend.db.session import session_scope
    from backend.services.models import activate_version, learn_model, list_versions

    with session_scope(settings) as db:
        if list_versions(db):
            return None
    _note("learning a model from the stored sessions (default preset) ...")
    bars = _StageBars()
    try:
        learned = learn_model(settings, name="demo", actor=settings.local_user, progress=bars)
    finally:
        bars.close()
    with session_scope(settings) as db:
        activate_version(db, learned.id, actor=settings.local_user)
    _note(
        f"model {learned.id}: {learned.n_skills} skills, {learned.n_behaviors} behaviors "
        f"in {learned.timing_s.get('total', 0):.1f} s (the console's active model)"
    )
    return learned.id


class _StageBars:
    """One progress bar per learning stage on standard error."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self._tqdm = tqdm
        self._bar = None
        self._stage = ""

    def __call__(self, stage: str, fraction: float) -> None:
        if stage != self._stage:
            self.close()
            self._stage = stage
            self._bar = self._tqdm(
                total=100,
                desc=f"{stage:<12}",
                file=sys.stderr,
                bar_format="{desc} {bar} {percentage:3.0f}%",
            )
        assert self._bar is not None
        self._bar.n = round(100 * min(max(fraction, 0.0), 1.0))
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.n = 100
            self._bar.close()
            self._bar = None


def _parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep:
            raise CliError(f"--set expects NAME=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def cmd_learn(args: argparse.Namespace, settings: Settings) -> int:
    from backend.services.models import learn_model

    _migrate(settings)
    params = {**_parse_overrides(args.set), "preset": args.preset}
    bars = _StageBars()
    try:
        learned = learn_model(
            settings,
            session_keys=args.sessions or None,
            params=params,
            name=args.name,
            actor=settings.local_user,
            progress=bars,
        )
    finally:
        bars.close()
    for w in learned.warnings:
        _note(f"warning: {w}")
    _out(
        args,
        asdict(learned),
        lambda: (
            f"model {learned.id}: {learned.n_skills} skills, {learned.n_behaviors} behaviors, "
            f"{learned.n_actions} actions in {learned.timing_s.get('total', 0):.1f} s"
        ),
    )
    return EXIT_OK


def cmd_models(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.services.models import list_versions, model_tree

    _migrate(settings)
    with session_scope(settings) as db:
        if args.model is not None:
            tree = model_tree(db, args.model)

            def show() -> str:
                lines = [
                    f"model {tree['id']} (v{tree['version']}, {tree['preset']}): {len(tree['skills'])} skills"
                ]
                for sk in tree["skills"]:
                    lines.append(
                        f"  skill {sk['id']} '{sk['name']}': {sk['n_trials']} trials, {sk['n_actions']} actions"
                    )
                    for b in sk["behaviors"]:
                        lines.append(
                            f"    behavior {b['id']} '{b['name']}': {b['n_actions']} actions"
                        )
                return "\n".join(lines)

            _out(args, tree, show)
            return EXIT_OK
        rows = list_versions(db)
    _out(
        args,
        rows,
        lambda: (
            "\n".join(
                f"{r['id']:>4} v{r['version']} {r['kind']:<9} {r['preset']:<8} {r['n_skills']:>3} skills "
                f"{r['n_behaviors']:>4} behaviors {'*active*' if r['active'] else ''}"
                for r in rows
            )
            or "no models yet (tlfd learn)"
        ),
    )
    return EXIT_OK


def _read_bundles(files: Sequence[str], settings: Settings) -> list[Any]:
    from backend.demonstrations import BundleError, read_bundle

    out = []
    for f in files:
        try:
            out.append(read_bundle(f, max_bytes=settings.max_upload_bytes))
        except FileNotFoundError:
            raise CliError(f"{f}: no such file") from None
        except BundleError as exc:
            raise CliError(f"{f}: {exc}") from None
    return out


def _decision_writer(sink: IO[str]) -> Callable[[dict], None]:
    def write(d: dict) -> None:
        sink.write(json.dumps(d, default=str) + "\n")

    return write


def cmd_evaluate(args: argparse.Namespace, settings: Settings) -> int:
    from backend.learning.evaluation import format_table
    from backend.services.evaluation import run_evaluation

    train, test = _read_bundles(args.train, settings), _read_bundles(args.test, settings)
    if args.model is not None:
        _migrate(settings)
    sink = open(args.decisions, "w") if args.decisions else None  # noqa: SIM115 - closed below
    bars = _StageBars()
    try:
        result = run_evaluation(
            settings,
            train=train,
            test=test,
            preset=args.preset,
            k=args.k,
            threshold=args.threshold,
            learning_overrides=_parse_overrides(args.set),
            model_id=args.model,
            decisions=_decision_writer(sink) if sink else None,
            progress=bars,
        )
    finally:
        bars.close()
        if sink:
            sink.close()
    _out(args, result, lambda: format_table(result))
    return EXIT_OK


# --------------------------------------------------------------------------- users


def _read_password(prompt: str = "password: ") -> str:
    """From the terminal (asked twice, not echoed) or, when piped, one line of standard input."""
    if not sys.stdin.isatty():
        return sys.stdin.readline().rstrip("\r\n")
    import getpass

    first = getpass.getpass(prompt)
    if getpass.getpass("again: ") != first:
        raise CliError("the two passwords differ")
    return first


def cmd_users_add(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.services.users import create_user

    _migrate(settings)
    password = args.password if args.password is not None else _read_password()
    with session_scope(settings) as db:
        user = create_user(db, args.name, password, args.role, actor=settings.local_user)
        row = {"username": user.username, "role": user.role}
    _out(args, row, f"created {row['role']} {row['username']!r}")
    return EXIT_OK


def cmd_users_list(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.services.users import list_users

    _migrate(settings)
    with session_scope(settings) as db:
        rows = [
            {"username": u.username, "role": u.role, "disabled": u.disabled} for u in list_users(db)
        ]
    _out(
        args,
        rows,
        lambda: (
            "\n".join(
                f"{r['username']:<24} {r['role']:<10} {'disabled' if r['disabled'] else ''}"
                for r in rows
            )
            or "no users (tlfd users add NAME --role ROLE)"
        ),
    )
    return EXIT_OK


def cmd_token_create(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.services.users import create_token, get_user

    _migrate(settings)
    with session_scope(settings) as db:
        row, token = create_token(db, get_user(db, args.user), args.name, actor=settings.local_user)
        out = {"id": row.id, "user": args.user, "name": row.name, "token": token}
    _note(
        f"API token {out['id']} for {args.user}: shown once, send it as 'Authorization: Bearer <token>'"
    )
    _out(args, out, token)
    return EXIT_OK


def cmd_participants(args: argparse.Namespace, settings: Settings) -> int:
    from backend.db.session import session_scope
    from backend.services import participants as service

    _migrate(settings)
    if args.participants_command == "list":
        with session_scope(settings) as db:
            rows = [asdict(p) for p in service.list_participants(db)]
        _out(
            args,
            rows,
            lambda: (
                "\n".join(f"{r['code']:<16} {r['n_sessions']:>3} sessions" for r in rows)
                or "no participants stored"
            ),
        )
    elif args.participants_command == "export":
        with session_scope(settings) as db:
            doc = service.export_participant(db, args.code, actor=settings.local_user)
        text = json.dumps(doc, indent=2)
        if args.out:
            Path(args.out).write_text(text + "\n")
            _note(f"wrote everything stored about {args.code} to {args.out}")
        else:
            print(text)
    else:
        if not args.yes:
            raise CliError(
                f"deleting {args.code} removes their sessions and records for good and withdraws "
                "the models learned from them: pass --yes"
            )
        with session_scope(settings) as db:
            report = asdict(service.delete_participant(db, args.code, actor=settings.local_user))
        _out(
            args,
            report,
            f"deleted {report['n_sessions']} sessions and {report['n_records']} records; "
            f"withdrew models {report['withdrawn_model_ids'] or 'none'}",
        )
    return EXIT_OK


def ensure_local_admin(settings: Settings) -> str:
    """Make sure a local 'admin' exists; returns how to log in (a new password is shown once)."""
    from backend.db.session import session_scope
    from backend.services.users import ensure_admin

    given = settings.admin_password.get_secret_value() if settings.admin_password else None
    with session_scope(settings) as db:
        user, shown = ensure_admin(db, given, actor=settings.local_user)
        name = user.username
    where = f"http://{settings.host}:{settings.port}/login"
    if given:
        return f"log in at {where} as {name!r} with the password in TLFD_ADMIN_PASSWORD"
    if shown:
        return (
            f"log in at {where} as {name!r} with password {shown}\n"
            "(shown once, stored hashed; set TLFD_ADMIN_PASSWORD to choose it)"
        )
    return (
        f"log in at {where} as {name!r} with the password shown when it was created "
        "(or set TLFD_ADMIN_PASSWORD to reset it)"
    )


# --------------------------------------------------------------------------- backup


def cmd_backup(args: argparse.Namespace, settings: Settings) -> int:
    from backend.services.backup import create_backup

    # No migration first: the archive records the store exactly as it is, at its revision.
    report = create_backup(settings, args.file)
    _out(
        args,
        asdict(report),
        lambda: (
            f"wrote {report.path} ({report.bytes / 1e6:.1f} MB): {report.n_sessions} sessions, "
            f"{report.counts.get('model_versions', 0)} model versions, "
            f"{sum(report.counts.values())} rows in {len(report.counts)} tables"
        ),
    )
    return EXIT_OK


def cmd_restore(args: argparse.Namespace, settings: Settings) -> int:
    from backend.services.backup import restore_backup

    report = restore_backup(settings, args.file)
    _out(
        args,
        asdict(report),
        lambda: (
            f"restored {report.path} into {settings.resolved_database_url}: "
            f"{report.n_sessions} sessions, {sum(report.counts.values())} rows"
        ),
    )
    return EXIT_OK


# --------------------------------------------------------------------------- service


def cmd_migrate(args: argparse.Namespace, settings: Settings) -> int:
    _migrate(settings)
    _out(
        args,
        {"database": settings.resolved_database_url, "status": "at head"},
        "database schema is at head",
    )
    return EXIT_OK


def _serve(settings: Settings) -> None:
    import uvicorn

    from backend.api.main import create_app

    _note(
        f"console: http://{settings.host}:{settings.port}/   API docs: http://{settings.host}:{settings.port}/docs"
    )
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="warning")


def cmd_serve(args: argparse.Namespace, settings: Settings) -> int:
    settings = settings.model_copy(
        update={"host": args.host or settings.host, "port": args.port or settings.port}
    )
    _migrate(settings)
    _serve(settings)
    return EXIT_OK


def cmd_demo(args: argparse.Namespace, settings: Settings) -> int:
    settings = settings.model_copy(
        update={
            "host": args.host or settings.host,
            "port": args.port or settings.port,
            "start_bridge": not args.no_robot,
        }
    )
    _migrate(settings)
    n = ensure_bundled_dataset(settings)
    if n:
        _note(f"imported {n} simulated sessions into {settings.resolved_database_url}")
    ensure_demo_model(settings)
    if settings.start_bridge:
        _note(f"simulated NAO: 3D view at http://127.0.0.1:{settings.viser_port}/")
    print(f"Transparent LfD Console: http://{settings.host}:{settings.port}/", flush=True)
    print(ensure_local_admin(settings), flush=True)
    _serve(settings)
    return EXIT_OK


def cmd_bridge(args: argparse.Namespace, settings: Settings) -> int:
    from robot_bridge.server import serve_bridge

    serve_bridge(
        port=args.port or settings.bridge_port,
        viser_port=args.viser_port or settings.viser_port,
        robot=args.robot or settings.robot,
        nao_url=args.nao_url,
    )
    return EXIT_OK


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    from backend.simulation.__main__ import add_arguments as add_simulation_arguments

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--json", action="store_true", help="print only JSON on stdout (progress on stderr)"
    )
    common.add_argument(
        "--data-dir", help="where the SQLite store lives (default: ./data or TLFD_DATA_DIR)"
    )

    p = argparse.ArgumentParser(
        prog="tlfd", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser(
        "import", parents=[common], help="store demonstration bundles (.json / .json.gz)"
    )
    s.add_argument("files", nargs="+", metavar="FILE")
    s.add_argument(
        "--replace", action="store_true", help="overwrite stored sessions with the same id"
    )
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("list", parents=[common], help="list stored sessions")
    s.add_argument("--participant", help="only this participant's sessions")
    s.set_defaults(func=cmd_list)

    s = sub.add_parser("export", parents=[common], help="write stored sessions back as bundles")
    s.add_argument("sessions", nargs="*", metavar="SESSION_ID")
    s.add_argument("--all", action="store_true", help="every stored session")
    s.add_argument("--out", "-o", help="a directory (or one .json/.json.gz file); default: stdout")
    s.add_argument("--gzip", action="store_true", help="write .json.gz files")
    s.add_argument("--no-annotations", action="store_true", help="leave annotations out")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser(
        "backup", parents=[common], help="write everything stored to one archive (tlfd.backup/1)"
    )
    s.add_argument("file", metavar="FILE", help="the archive to write (a .zip)")
    s.set_defaults(func=cmd_backup)

    s = sub.add_parser(
        "restore", parents=[common], help="load a backup archive into an empty store"
    )
    s.add_argument("file", metavar="FILE")
    s.set_defaults(func=cmd_restore)

    s = sub.add_parser("delete", parents=[common], help="delete stored sessions")
    s.add_argument("sessions", nargs="+", metavar="SESSION_ID")
    s.set_defaults(func=cmd_delete)

    s = sub.add_parser(
        "simulate", parents=[common], help="write seeded simulated DTT sessions as bundles"
    )
    add_simulation_arguments(s)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser(
        "learn",
        parents=[common],
        help="learn a model (skills, behaviors, actions) from stored sessions",
    )
    s.add_argument(
        "sessions", nargs="*", metavar="SESSION_ID", help="default: every stored session"
    )
    s.add_argument("--preset", default="default", choices=["default", "paper"])
    s.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a learning parameter; VALUE is JSON (n_skills=12, settle_trials=false)",
    )
    s.add_argument("--name", default="", help="a name for the model")
    s.set_defaults(func=cmd_learn)

    s = sub.add_parser("models", parents=[common], help="list models, or show one model's tree")
    s.add_argument("model", nargs="?", type=int, metavar="MODEL_ID")
    s.set_defaults(func=cmd_models)

    s = sub.add_parser(
        "evaluate",
        parents=[common],
        help="learn from training bundles and score on test bundles (Table I)",
    )
    s.add_argument(
        "--train", nargs="+", required=True, metavar="FILE", help="annotated training bundles"
    )
    s.add_argument(
        "--test", nargs="+", required=True, metavar="FILE", help="annotated test bundles"
    )
    s.add_argument("--preset", default="default", choices=["default", "paper"])
    s.add_argument("--k", type=int, help="neighbors that vote (paper: 1)")
    s.add_argument(
        "--threshold", type=float, help="certainty threshold in D_a units (default: calibrated)"
    )
    s.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a learning parameter",
    )
    s.add_argument(
        "--model", type=int, metavar="MODEL_ID", help="score this stored (e.g. repaired) model"
    )
    s.add_argument("--decisions", metavar="FILE", help="write one JSON line per scored decision")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("users", help="people who may log in, each with one role")
    users = s.add_subparsers(dest="users_command", required=True, metavar="ACTION")
    u = users.add_parser("add", parents=[common], help="create a user")
    u.add_argument("name", metavar="NAME")
    u.add_argument("--role", required=True, choices=["admin", "therapist", "wizard", "researcher"])
    u.add_argument("--password", help="default: asked for (or one line of standard input)")
    u.set_defaults(func=cmd_users_add)
    u = users.add_parser("list", parents=[common], help="list users")
    u.set_defaults(func=cmd_users_list)

    s = sub.add_parser("participants", help="participants' data: list, export, delete")
    part = s.add_subparsers(dest="participants_command", required=True, metavar="ACTION")
    u = part.add_parser("list", parents=[common], help="participants and their session counts")
    u.set_defaults(func=cmd_participants)
    u = part.add_parser("export", parents=[common], help="everything stored about one, as JSON")
    u.add_argument("code", metavar="CODE")
    u.add_argument("--out", "-o", help="a file (default: standard output)")
    u.set_defaults(func=cmd_participants)
    u = part.add_parser(
        "delete", parents=[common], help="delete one and all derived; withdraw their models"
    )
    u.add_argument("code", metavar="CODE")
    u.add_argument("--yes", action="store_true", help="yes, delete for good")
    u.set_defaults(func=cmd_participants)

    s = sub.add_parser("token", help="API tokens for scripts")
    tokens = s.add_subparsers(dest="token_command", required=True, metavar="ACTION")
    t = tokens.add_parser("create", parents=[common], help="create a token (printed once)")
    t.add_argument("--user", required=True, metavar="NAME")
    t.add_argument("--name", default="", help="what the token is for")
    t.set_defaults(func=cmd_token_create)

    s = sub.add_parser(
        "migrate", parents=[common], help="bring the database schema to the newest version"
    )
    s.set_defaults(func=cmd_migrate)

    for name, func, text in (
        ("serve", cmd_serve, "run the web service"),
        (
            "demo",
            cmd_demo,
            "store the bundled simulated dataset and learn a model (if none), run the service",
        ),
    ):
        s = sub.add_parser(name, parents=[common], help=text)
        s.add_argument("--host", help="interface to listen on (default 127.0.0.1)")
        s.add_argument("--port", type=int, help="port (default 8000)")
        if name == "demo":
            s.add_argument(
                "--no-robot", action="store_true", help="do not start the simulated NAO bridge"
            )
        s.set_defaults(func=func)

    s = sub.add_parser(
        "bridge", parents=[common], help="run the robot bridge (simulated NAO, or a real one)"
    )
    s.add_argument("--port", type=int, help="WebSocket port (default 8765)")
    s.add_argument("--viser-port", type=int, help="3D view port (default 8081)")
    s.add_argument("--robot", choices=["sim", "nao"], help="default: sim")
    s.add_argument("--nao-url", help="NAOqi URL for --robot nao, e.g. tcp://nao.local:9559")
    s.set_defaults(func=cmd_bridge)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    args = build_parser().parse_args(argv)
    if args.data_dir:
        os.environ["TLFD_DATA_DIR"] = args.data_dir
        get_settings.cache_clear()
    settings = get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        return args.func(args, settings)
    except CliError as exc:
        _note(f"tlfd {args.command}: {exc}")
        return EXIT_ERROR
    except (LookupError, ValueError) as exc:
        # Domain errors (unknown session, session exists, invalid bundle) carry their own message.
        _note(f"tlfd {args.command}: {exc}")
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
