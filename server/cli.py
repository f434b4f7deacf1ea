"""The ``riso`` command line: serve, simulate-study, calibrate-operator, bench, hw check.

Each subcommand imports what it needs when it runs, so ``riso --help`` is instant and a missing
optional extra only affects the command that needs it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path


def _serve(args: argparse.Namespace) -> int:
    from server.main import serve

    return serve(
        host=args.host,
        port=args.port,
        view_port=args.view_port,
        viser_port=args.viser_port,
        backend=args.backend,
        rig=args.rig,
        allow_lan=args.allow_lan,
    )


def _simulate_study(args: argparse.Namespace) -> int:
    from studies.analysis import replications_table, results_table
    from studies.figures import write_figures
    from studies.runner import StudyDesign, runs_table, simulate_replications

    conditions = tuple(c.strip() for c in str(args.conditions).split(","))
    if len(conditions) != 2 or not all(conditions):
        raise ValueError(
            f"--conditions needs two names separated by a comma, got {args.conditions!r}"
        )
    if args.replications < 1:
        raise ValueError("--replications must be at least 1")
    design = StudyDesign(
        conditions=(conditions[0], conditions[1]),
        common_random_numbers=args.common_random_numbers,
    )
    total_width = 30

    def progress(done: int, total: int) -> None:
        filled = int(total_width * done / total)
        bar = "#" * filled + "-" * (total_width - filled)
        print(f"\rruns [{bar}] {done}/{total}", end="", file=sys.stderr, flush=True)

    results, replications = simulate_replications(
        args.participants,
        args.seed,
        args.replications,
        protocol_name=args.protocol,
        workers=args.workers,
        progress=progress,
        design=design,
    )
    print(file=sys.stderr)
    if args.replications == 1:
        # A single study keeps the results JSON of CONTRACTS.md §5 without the replications.
        results.pop("replications")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    print(runs_table(replications[0]))
    print()
    if args.replications > 1:
        print(f"First replication (seed {args.seed}):")
    print(results_table(results))
    if args.replications > 1:
        print(replications_table(results))
    print(f"\nresults written to {out}")
    if args.figures:
        paths = write_figures(results, Path(args.figures))
        print("figures: " + ", ".join(str(p) for p in paths))
    return 0


def _calibrate_operator(args: argparse.Namespace) -> int:
    import time

    from studies.calibration import Budget, calibrate, write_operator_model

    # A count not given keeps Budget's default: the committed fit's.
    given = {
        "evaluations": args.budget,
        "runs_per_eval": args.runs_per_eval,
        "final_runs": args.final_runs,
    }
    budget = Budget(
        **{name: value for name, value in given.items() if value is not None},
        max_sim_time_s=args.max_sim_time_s,
    )
    budget.validate()

    def progress(done: int, best: float) -> None:
        print(f"\rcandidates {done}/{budget.evaluations}, best loss {best:.3f}", end="",
              file=sys.stderr, flush=True)  # fmt: skip

    t0 = time.perf_counter()
    doc = calibrate(args.seed, budget, workers=args.workers, progress=progress)
    print(file=sys.stderr)
    out = Path(args.out)
    write_operator_model(doc, out)
    fit = doc["fit"]
    print("statistic                 target  simulated  residual")
    for name, row in fit["statistics"].items():
        print(f"{name:<24} {row['target']:7.3f}  {row['simulated']:9.3f}  {row['residual']:+8.3f}")
    print("\nobject               paper %  simulated %")
    for name, row in fit["per_object"].items():
        print(f"{name:<20} {row['paper_pct']:7.1f}  {row['simulated_pct']:11.1f}")
    mean = fit["mean_success_pct"]
    print(f"{'mean':<20} {mean['paper']:7.1f}  {mean['simulated']:11.1f}")
    print(f"\nparameters: {json.dumps({k: doc['population'][k] for k in doc['fitted']})}")
    print(f"operator model written to {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from server.bench.runner import run_benchmarks

    return run_benchmarks(only=args.only)


def _hw_check(args: argparse.Namespace) -> int:
    from riso_control.drivers.check import check_rig

    reports = check_rig(Path(args.rig))
    ok = True
    for report in reports:
        status = "ok" if report.ok else "FAILED"
        print(f"{report.device}: {status} - {report.detail}")
        ok = ok and report.ok
    return 0 if ok else 1


#: ``riso serve --help``'s list of its settings from the environment (``server.config.Settings``;
#: a test holds every name here to a field of it).
SERVE_ENVIRONMENT = """\
settings from the environment (every field of server.config.Settings, as RISO_<FIELD>):
  RISO_DATABASE_URL  SQLAlchemy URL of the study database, e.g.
                     postgresql+psycopg://user@host/db (default: the SQLite file
                     riso.sqlite3 in RISO_DATA_DIR)
  RISO_DATA_DIR      the SQLite file, the admin token, the station's lock (default ./data)
  RISO_ADMIN_TOKEN   the dashboard's token (default: generated once, kept in
                     RISO_DATA_DIR/admin_token)
  RISO_STATION       this station's name (default <backend>-<host name>); one per rig
  RISO_SPOOL_DIR     where samples wait while the database cannot take them
                     (default RISO_DATA_DIR/spool; best on another filesystem)
  RISO_PORT, RISO_VIEW_PORT, RISO_HOST, RISO_BACKEND, RISO_RIG  as the options above
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="riso", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser(
        "serve",
        help="run the whole system (sim backend, SQLite by default)",
        epilog=SERVE_ENVIRONMENT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    serve.add_argument("--host", default=None, help="listen address (default 127.0.0.1)")
    serve.add_argument(
        "--port", type=int, default=None, help="the dashboard, console and API (default 8000)"
    )
    serve.add_argument(
        "--view-port",
        type=int,
        default=None,
        help="the 3D view's own origin, framed by the console (default 8001, same host)",
    )
    serve.add_argument(
        "--viser-port", type=int, default=None, help="viser's own process (loopback only)"
    )
    serve.add_argument("--backend", choices=["sim", "hardware"], default=None)
    serve.add_argument("--rig", type=Path, default=None, help="rig.toml for the hardware backend")
    serve.add_argument(
        "--allow-lan",
        action="store_true",
        help="allow a non-loopback --host (the lab network); loopback only otherwise",
    )
    serve.set_defaults(func=_serve)

    study = sub.add_parser("simulate-study", help="run the protocol with simulated participants")
    study.add_argument("--participants", type=int, default=10)
    study.add_argument(
        "--protocol", default="riso-2023", help="a shipped protocol's name or a protocol file"
    )
    study.add_argument("--seed", type=int, default=1)
    study.add_argument("--out", required=True, help="results JSON file")
    study.add_argument("--figures", default=None, help="folder for the figures")
    study.add_argument("--workers", type=int, default=None, help="processes (default: cores)")
    study.add_argument(
        "--replications",
        type=int,
        default=1,
        help="independent studies with seeds S..S+K-1; reports each metric's effect and power",
    )
    study.add_argument(
        "--conditions",
        default="human,shared",
        help="the two arms, baseline first (default human,shared; human,human is an A/A study)",
    )
    study.add_argument(
        "--common-random-numbers",
        "--paired-layout",
        action="store_true",
        help="same object layout and noise draws for a participant's two runs (variance "
        "reduction; default: a fresh random layout per run, as a real study)",
    )
    study.set_defaults(func=_simulate_study)

    calib = sub.add_parser(
        "calibrate-operator",
        help="fit the simulated operator to the Human-condition data only",
    )
    calib.add_argument("--out", required=True, help="operator-model JSON file")
    calib.add_argument("--seed", type=int, default=1)
    calib.add_argument(
        "--budget",
        type=int,
        help="candidate parameter sets to evaluate (default: the committed fit's)",
    )
    calib.add_argument(
        "--runs-per-eval",
        type=int,
        help="Human runs per candidate (default: the committed fit's)",
    )
    calib.add_argument(
        "--final-runs",
        type=int,
        help="runs of the reported fit (default: the committed fit's)",
    )
    calib.add_argument("--workers", type=int, default=None, help="processes (default: cores)")
    calib.add_argument(
        "--max-sim-time-s",
        type=float,
        default=None,
        help="cut every run short (quick checks of the machinery only; not a fit)",
    )
    calib.set_defaults(func=_calibrate_operator)

    bench = sub.add_parser("bench", help="print the performance figures")
    bench.add_argument("--only", default=None, help="run one benchmark by name")
    bench.set_defaults(func=_bench)

    hw = sub.add_parser("hw", help="hardware tools")
    hw_sub = hw.add_subparsers(dest="hw_command", required=True)
    check = hw_sub.add_parser("check", help="connect each configured device and report it")
    check.add_argument("--rig", required=True)
    check.set_defaults(func=_hw_check)
    return parser


#: Our own packages log at INFO; everything else (uvicorn's access lines, Alembic's migration
#: chatter, fontTools, httpx...) only from WARNING up unless ``--verbose``.
OWN_LOGGERS = ("riso", "riso_control", "server", "studies")


def configure_logging(*, verbose: bool) -> None:
    """Quiet by default: our INFO lines, third-party warnings; ``--verbose``: everything."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        force=True,
    )
    if not verbose:
        for name in OWN_LOGGERS:
            logging.getLogger(name).setLevel(logging.INFO)
        # Alembic sets its logger to INFO when a migration runs from alembic.ini; from here it
        # stays at WARNING (uvicorn is started at log level warning by server/main.py).
        logging.getLogger("alembic").setLevel(logging.WARNING)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(verbose=args.verbose)
    try:
        code: int = args.func(args)
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError) as exc:  # ProtocolError is a ValueError
        print(f"riso: error: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
