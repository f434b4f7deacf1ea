"""``riso bench``: every performance figure the issues name, one per line, ``name: value unit``.

Groups run in order and each prints as it finishes; ``--only NAME`` runs the group that makes
NAME and prints just that line. Figures are medians (or p99 where the name says so) measured on
this machine as it is: run them on a quiet machine for figures to compare.
"""

from __future__ import annotations

import logging
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from server.bench.core import Figure, bench_intent, bench_sim_contact, bench_tick

log = logging.getLogger(__name__)

POSTGRES_URL = os.environ.get(
    "RISO_BENCH_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def _sim() -> list[Figure]:
    """``Simulator.step`` alone, replaying a simulated participant's whole Shared run.

    The commands of one run (15 objects, a study-like mix of free motion and contact) are
    recorded, then replayed into a fresh simulator three times; the figure is the simulated
    period over the median step time. The worst case (constant contact) follows.
    """
    from riso_control.backends.sim import SimBackend
    from riso_control.records import RobotCommand
    from riso_control.scene import random_layout
    from riso_control.sim import world
    from studies.protocol import load_protocol
    from studies.runner import participant_skill, run_seed, simulate_run

    commands: list[RobotCommand] = []
    # Recorded where the station hands them to the simulator: the compiled Simulator's methods
    # (riso_control/_native.py) cannot be replaced.
    original = SimBackend.send

    def recording_send(self: SimBackend, command: RobotCommand) -> None:
        commands.append(command)
        original(self, command)

    protocol = load_protocol()
    seed = run_seed(1, 0, "shared")
    SimBackend.send = recording_send  # type: ignore[method-assign]
    try:
        simulate_run(protocol, "shared", participant_skill(1, 0), seed)
    finally:
        SimBackend.send = original  # type: ignore[method-assign]
    specs = protocol.catalog()
    layout = random_layout(specs, seed)
    steps: list[float] = []
    for _ in range(3):
        sim = world.Simulator(specs, layout)
        for command in commands:
            sim.apply(command)
            t0 = time.perf_counter()
            sim.step()
            steps.append(time.perf_counter() - t0)
    factor = world.SimConfig().dt_s / statistics.median(steps)
    return [Figure("sim_realtime_factor", factor, "x"), *bench_sim_contact()]


def _study() -> list[Figure]:
    from studies.runner import simulate_study

    t0 = time.perf_counter()
    _, runs = simulate_study(10, 1)
    wall = time.perf_counter() - t0
    sim_s = sum(r.sim_time_s for r in runs)
    return [
        Figure("study_10_s", wall, "s"),
        Figure("study_10_realtime_factor", sim_s / wall, "x"),
        Figure("study_10_ticks", float(sum(r.ticks for r in runs)), "ticks"),
    ]


def _power() -> list[Figure]:
    """20 replications of the 10-participant Human vs Shared study, all 400 runs in one pool."""
    from studies.runner import simulate_replications

    t0 = time.perf_counter()
    _, replications = simulate_replications(10, 1, 20)
    wall = time.perf_counter() - t0
    runs = [r for study in replications for r in study]
    return [
        Figure("power_20x10_s", wall, "s"),
        Figure("power_20x10_run_s", wall / len(runs), "s/run"),
    ]


def _db() -> list[Figure]:
    from server.bench.db import bench_sample_writes

    figures = []
    with tempfile.TemporaryDirectory() as tmp:
        sqlite_url = f"sqlite:///{Path(tmp) / 'bench.sqlite3'}"
        figures.append(Figure("sqlite_samples_per_s", bench_sample_writes(sqlite_url), "samples/s"))
    figures.append(Figure("postgres_samples_per_s", bench_sample_writes(POSTGRES_URL), "samples/s"))
    return figures


def _export() -> list[Figure]:
    from server.bench.db import bench_export

    with tempfile.TemporaryDirectory() as tmp:
        seconds, peak_mb = bench_export(f"sqlite:///{Path(tmp) / 'export.sqlite3'}")
    return [
        Figure("export_1m_samples_s", seconds, "s"),
        Figure("export_1m_samples_peak_mb", peak_mb, "MB"),
    ]


def _console() -> list[Figure]:
    from server.bench.console import bench_console_input

    input_hz, draw_hz = bench_console_input()
    return [
        Figure("console_input_hz", input_hz, "frames/s"),
        Figure("console_draw_hz", draw_hz, "frames/s"),
    ]


def machine_sleep_baseline(seconds: float = 10.0, period_s: float = 0.01) -> tuple[float, float]:
    """p99 lateness [ms] and overruns per minute of a bare ``time.sleep`` loop at ``period_s``.

    Nothing but the clock and the scheduler: what this machine allows any 100 Hz loop before our
    code runs. On a virtual machine whose vCPUs the host deschedules, this alone misses 2 ms.
    """
    devs: list[float] = []
    overruns = 0
    next_s = time.monotonic()
    end_s = next_s + seconds
    while next_s < end_s:
        now = time.monotonic()
        if now < next_s:
            time.sleep(next_s - now)
            now = time.monotonic()
        devs.append(now - next_s)
        if now - next_s > period_s:
            overruns += 1
            next_s = now
        next_s += period_s
    devs.sort()
    return devs[int(0.99 * (len(devs) - 1))] * 1e3, overruns * 60.0 / seconds


def _loop() -> list[Figure]:
    from server.bench.loop import bench_loop

    base_p99_ms, base_overruns = machine_sleep_baseline()
    r = bench_loop()
    return [
        Figure("machine_sleep_p99_dev_ms", base_p99_ms, "ms"),
        Figure("machine_sleep_overruns_per_min", base_overruns, "1/min"),
        Figure("loop_p99_dev_ms", r["loop_p99_dev_ms"], "ms"),
        Figure("loop_overruns_per_min", r["loop_overruns_per_min"], "1/min"),
        Figure("input_latency_p99_ms", r["input_latency_p99_ms"], "ms"),
        Figure("input_latency_median_ms", r["input_latency_median_ms"], "ms"),
        Figure("loop_p99_dev_load_ms", r["loop_p99_dev_load_ms"], "ms"),
        # During a samples export downloaded again and again (made in a child process).
        Figure("loop_p99_dev_export_ms", r["loop_p99_dev_export_ms"], "ms"),
        Figure("loop_max_dev_export_ms", r["loop_max_dev_export_ms"], "ms"),
    ]


def _viewer() -> list[Figure]:
    from server.bench.viewer import bench_loop_viewer, viser_fps

    r = bench_loop_viewer()
    return [
        Figure("viser_fps", viser_fps(), "frames/s"),
        Figure("loop_p99_dev_viewer_ms", r["loop_p99_dev_viewer_ms"], "ms"),
        # The same server and clients without the 3D view, measured back to back with it (a
        # descheduled vCPU moves both figures alike; their difference is the viewer's cost).
        Figure("loop_p99_dev_viewer_idle_ms", r["loop_p99_dev_viewer_idle_ms"], "ms"),
        Figure("viewer_fps_proxied", r["viewer_fps_connected"], "frames/s"),
    ]


#: (group, the names it makes, the function). Order: fast and pure first.
GROUPS: list[tuple[str, tuple[str, ...], Callable[[], list[Figure]]]] = [
    ("intent", ("intent_15x3_us", "intent_500x3_us", "intent_loop_ratio_15x3",
                "intent_loop_ratio_500x3"), bench_intent),
    ("tick", ("tick_15_us",), bench_tick),
    ("sim", ("sim_realtime_factor", "sim_contact_realtime_factor"), _sim),
    ("study", ("study_10_s", "study_10_realtime_factor", "study_10_ticks"), _study),
    ("power", ("power_20x10_s", "power_20x10_run_s"), _power),
    ("db", ("sqlite_samples_per_s", "postgres_samples_per_s"), _db),
    ("export", ("export_1m_samples_s", "export_1m_samples_peak_mb"), _export),
    ("loop", ("machine_sleep_p99_dev_ms", "machine_sleep_overruns_per_min", "loop_p99_dev_ms",
              "loop_overruns_per_min", "input_latency_p99_ms", "input_latency_median_ms",
              "loop_p99_dev_load_ms", "loop_p99_dev_export_ms", "loop_max_dev_export_ms"), _loop),
    ("console", ("console_input_hz", "console_draw_hz"), _console),
    ("viewer", ("viser_fps", "loop_p99_dev_viewer_ms", "loop_p99_dev_viewer_idle_ms",
                "viewer_fps_proxied"), _viewer),
]  # fmt: skip


def run_benchmarks(only: str | None = None) -> int:
    """Print the figures; exit code 2 for an unknown ``--only`` name, 1 if a group failed."""
    names = {name for _, group_names, _ in GROUPS for name in group_names}
    if only is not None and only not in names and only not in {g for g, _, _ in GROUPS}:
        print(f"riso bench: unknown benchmark {only!r}; known: {sorted(names)}", file=sys.stderr)
        return 2
    from riso_control import _native

    # Every figure below depends on it, so it heads the output.
    build = "compiled" if _native.STATUS.compiled else "interpreted"
    print(f"# per-tick modules: {build} ({_native.STATUS.reason})", flush=True)
    failed = False
    for group, group_names, fn in GROUPS:
        if only is not None and only != group and only not in group_names:
            continue
        try:
            figures = fn()
        except Exception as exc:
            # One missing piece (say, no PostgreSQL) must not hide the other figures.
            log.exception("benchmark group %s failed", group)
            print(f"# {group}: failed: {exc}", flush=True)
            failed = True
            continue
        for figure in figures:
            if only is None or only in (group, figure.name):
                print(figure.line(), flush=True)
    return 1 if failed else 0
