"""The ``riso`` command line: serve, simulate-study, bench, hw check.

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
        viser_port=args.viser_port,
        backend=args.backend,
        rig=args.rig,
        allow_lan=args.allow_lan,
    )


def _simulate_study(args: argparse.Namespace) -> int:
    from studies.analysis import results_table
    from studies.figures import write_figures
    from studies.runner import runs_table, simulate_study

    total_width = 30

    def progress(done: int, total: int) -> None:
        filled = int(total_width * done / total)
        bar = "#" * filled + "-" * (total_width - filled)
        print(f"\rruns [{bar}] {done}/{total}", end="", file=sys.stderr, flush=True)

    results, runs = simulate_study(
        args.participants, args.seed, workers=args.workers, progress=progress
    )
    print(file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    print(runs_table(runs))
    print()
    print(results_table(results))
    print(f"\nresults written to {out}")
    if args.figures:
        paths = write_figures(results, Path(args.figures))
        print("figures: " + ", ".join(str(p) for p in paths))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from server.bench import run_benchmarks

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="riso", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the whole system (sim backend, SQLite by default)")
    serve.add_argument("--host", default=None, help="listen address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None)
    serve.add_argument("--viser-port", type=int, default=None)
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
    study.add_argument("--seed", type=int, default=1)
    study.add_argument("--out", required=True, help="results JSON file")
    study.add_argument("--figures", default=None, help="folder for the figures")
    study.add_argument("--workers", type=int, default=None, help="processes (default: cores)")
    study.set_defaults(func=_simulate_study)

    bench = sub.add_parser("bench", help="print the performance figures")
    bench.add_argument("--only", default=None, help="run one benchmark by name")
    bench.set_defaults(func=_bench)

    hw = sub.add_parser("hw", help="hardware tools")
    hw_sub = hw.add_subparsers(dest="hw_command", required=True)
    check = hw_sub.add_parser("check", help="connect each configured device and report it")
    check.add_argument("--rig", required=True)
    check.set_defaults(func=_hw_check)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # Font subsetting and plotting chatter is not news to a researcher.
    for noisy in ("fontTools", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        code: int = args.func(args)
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError) as exc:
        print(f"riso: error: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
