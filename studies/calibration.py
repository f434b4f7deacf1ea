"""Fit the simulated operator to people, on the Human condition only (``riso calibrate-operator``).

Two data sets, both from pure teleoperation (α = 1):

* joystick statistics from the RISO authors' lab logs (``TELEOP_TARGETS``; source and method in
  ``studies/riso_2023/human-teleop-stats.md``, a copy of the project's data note): the logs were
  sampled at about 8 Hz, gaps over 0.2 s are not counted, and "active" means any of
  the three stick axes is non-zero. We compute the same figures from simulated Human runs the
  same way: the run is sampled every 0.125 s, the stick axes are the snapshot's axes after the
  input mapping's deadband (a value inside the deadband is zero, as the lab code's is), and
  speed is the backward difference of the logged end-effector position between samples;
* the paper's Table I, Human column, per-object success (``PAPER_HUMAN_SUCCESS``).

The fit varies the ``Population``'s fitted parameters (``FITTED``) with a seeded
Nelder-Mead search in log-parameter space. Every candidate is evaluated on the same participants
and layouts (common random numbers), so the objective is a deterministic function of the
parameters and the search is reproducible bit for bit from its seed. The Shared condition is
never simulated here.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import subprocess
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from riso_control import input_mapping as im
from riso_control.station import StationTick
from studies.participants import FITTED, Population, draw_skill
from studies.protocol import load_protocol

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]

#: Human-condition joystick figures (median over 13 runs, IQR) from the RISO authors' lab logs
#: (VT-Collab/RISO_Gripper, commit 4a3bf8c), as in studies/riso_2023/human-teleop-stats.md.
TELEOP_TARGETS: dict[str, tuple[float, float, float]] = {
    "active_share": (0.49, 0.39, 0.54),
    "single_axis_share": (0.59, 0.54, 0.65),
    "all_three_share": (0.10, 0.08, 0.16),
    "magnitude": (0.57, 0.52, 0.84),
    "full_deflection_share": (0.29, 0.25, 0.44),
    "bursts_per_min": (23.0, 22.0, 34.0),
    "burst_median_s": (0.40, 0.30, 0.50),
    "pause_median_s": (0.40, 0.40, 0.50),
    "speed_active_mps": (0.081, 0.071, 0.083),
    "released_motion_share": (0.08, 0.06, 0.10),
}

#: The paper's Table I, Human column: per-object success [%] (mean 80.3).
PAPER_HUMAN_SUCCESS: dict[str, float] = {
    "Chocolate Syrup": 100.0,
    "Glue Bottle": 100.0,
    "Lego Tower": 100.0,
    "Beans": 72.5,
    "Dice": 100.0,
    "Fidget Spinner": 100.0,
    "Lego Block": 60.0,
    "Metal Nuts": 80.0,
    "M&M's": 77.5,
    "Plastic Nuts": 75.0,
    "Toy Propeller": 60.0,
    "Toy Wheel (big)": 40.0,
    "Toy Wheel (small)": 90.0,
    "Washer": 60.0,
    "Wooden Block": 90.0,
}

#: The lab logs' sampling period (about 8 Hz) and the gap beyond which time is not counted [s].
SAMPLE_PERIOD_S = 0.125
MAX_GAP_S = 0.2
FULL_DEFLECTION = 0.95
MOVING_MPS = 0.01

#: Starting point of the search: our prior guesses before any fit.
START = Population()
#: Bounds of each fitted parameter (the search works in log space inside them).
BOUNDS: dict[str, tuple[float, float]] = {
    "burst_median_s": (0.1, 2.0),
    "pause_median_s": (0.1, 2.0),
    "gain_per_m": (3.0, 60.0),
    "extra_axis_p": (0.02, 1.0),
    "full_push_p": (0.02, 1.0),
    "perception_scale": (0.2, 3.0),
}
#: Weight of the per-object success residuals against the joystick figures'.
SUCCESS_WEIGHT = 1.0


@dataclass(frozen=True)
class Budget:
    """How much work the fit does: candidates evaluated, and runs per candidate.

    The defaults are the committed fit's (``studies/riso_2023/operator_model.json``), so that
    ``riso calibrate-operator --seed 1`` reproduces it: 308 whole Human runs, about 15 minutes
    of two free cores (ours: six runs per candidate and 20 final runs, so that each object's
    success is known in 5 % steps; more candidates helped little, see the README).
    """

    evaluations: int = 48
    runs_per_eval: int = 6
    #: Runs for the final, reported evaluation of the chosen parameters.
    final_runs: int = 20
    #: Cut every run short after this much simulated time [s] (None: the whole protocol). Only
    #: for quick checks of the machinery; a real fit runs whole runs.
    max_sim_time_s: float | None = None

    def validate(self) -> None:
        if self.evaluations < 1 or self.runs_per_eval < 1 or self.final_runs < 1:
            raise ValueError("calibration budget: every count must be ≥ 1")
        if self.max_sim_time_s is not None and not self.max_sim_time_s > 1.0:
            raise ValueError("calibration budget: max_sim_time_s must be > 1 s")


# --- the statistics ------------------------------------------------------------------------------
class StickLog:
    """Per-tick stick axes (base-frame x, y, z after the deadband) and end-effector positions."""

    def __init__(self, mapping: im.InputMapping | None = None) -> None:
        self.mapping = mapping or im.InputMapping()
        self.t_s: list[float] = []
        self.axes: list[tuple[float, float, float]] = []
        self.ee_m: list[tuple[float, float, float]] = []

    def __call__(self, tick: StationTick) -> None:
        a = tick.snapshot.axes
        db = self.mapping.deadband
        # The three stick axes the mapping uses: left x, left y, right y (z).
        raw = (a[0], a[1], a[3])
        self.axes.append(tuple(v if abs(v) > db else 0.0 for v in raw))  # type: ignore[arg-type]
        self.t_s.append(tick.record.t_s)
        e = tick.record.ee_m
        self.ee_m.append((float(e[0]), float(e[1]), float(e[2])))


@dataclass(frozen=True)
class RunStats:
    """The lab logs' figures for one run (see the module docstring for the method)."""

    active_share: float
    single_axis_share: float
    all_three_share: float
    magnitude: float
    full_deflection_share: float
    bursts_per_min: float
    burst_median_s: float
    pause_median_s: float
    speed_active_mps: float
    released_motion_share: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


def _runs(flags: npt.NDArray[np.bool_]) -> list[tuple[int, int, bool]]:
    """Maximal runs of equal values: (start, end exclusive, value)."""
    out: list[tuple[int, int, bool]] = []
    n = flags.size
    if n == 0:
        return out
    edges = np.flatnonzero(np.diff(flags.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [n]])
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        out.append((s, e, bool(flags[s])))
    return out


def teleop_stats(
    t_s: Sequence[float],
    axes: npt.ArrayLike,
    ee_m: npt.ArrayLike,
    period_s: float = SAMPLE_PERIOD_S,
) -> RunStats:
    """The joystick figures of one run from its per-tick log, computed as the lab's were.

    Args:
        t_s: tick times [s], shape (T,), increasing.
        axes: stick axes after the deadband, shape (T, 3), each in -1..1.
        ee_m: end-effector positions, shape (T, 3), base frame [m].
        period_s: the logs' sampling period.

    Raises:
        ValueError: fewer than two samples, or shapes that disagree.
    """
    t = np.asarray(t_s, dtype=np.float64)
    ax = np.asarray(axes, dtype=np.float64)
    ee = np.asarray(ee_m, dtype=np.float64)
    if t.ndim != 1 or ax.shape != (t.size, 3) or ee.shape != (t.size, 3):
        raise ValueError("teleop_stats: need t (T,), axes (T, 3), ee (T, 3)")
    grid = np.arange(t[0], t[-1], period_s) if t.size else np.zeros(0)
    if grid.size < 2:
        raise ValueError("teleop_stats: the run is shorter than two samples")
    idx = np.minimum(np.searchsorted(t, grid, side="left"), t.size - 1)
    ts, a, p = t[idx], ax[idx], ee[idx]
    dt = np.diff(ts)
    counted = dt <= MAX_GAP_S
    # Each interval is credited to the sample that ends it (the state logged at that time).
    a1 = a[1:]
    nz = a1 != 0.0
    n_axes = nz.sum(axis=1)
    active = n_axes > 0
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.maximum(dt, 1e-9)
    w = np.where(counted, dt, 0.0)
    total_s = float(w.sum())
    active_s = float(w[active].sum())
    single = float(w[active & (n_axes == 1)].sum())
    three = float(w[active & (n_axes == 3)].sum())
    axis_vals = np.abs(a1[nz & counted[:, None]])
    moving = (speed > MOVING_MPS) & counted
    bursts = [r for r in _runs(active) if r[2]]
    pauses = [r for r in _runs(active) if not r[2]]
    # Leading and trailing pauses are not "between bursts".
    pauses = [r for r in pauses if r[0] > 0 and r[1] < active.size]

    def length_s(r: tuple[int, int, bool]) -> float:
        return float(w[r[0] : r[1]].sum())

    return RunStats(
        active_share=active_s / total_s if total_s > 0 else 0.0,
        single_axis_share=single / active_s if active_s > 0 else 0.0,
        all_three_share=three / active_s if active_s > 0 else 0.0,
        magnitude=float(np.mean(axis_vals)) if axis_vals.size else 0.0,
        full_deflection_share=(
            float(np.mean(axis_vals > FULL_DEFLECTION)) if axis_vals.size else 0.0
        ),
        bursts_per_min=60.0 * len(bursts) / total_s if total_s > 0 else 0.0,
        burst_median_s=float(np.median([length_s(r) for r in bursts])) if bursts else 0.0,
        pause_median_s=float(np.median([length_s(r) for r in pauses])) if pauses else 0.0,
        speed_active_mps=float(np.median(speed[active & counted])) if active.any() else 0.0,
        released_motion_share=(float(np.mean(~active[moving])) if moving.any() else 0.0),
    )


# --- one evaluation ----------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationRun:
    """One simulated Human run of the fit: its figures and which objects it delivered."""

    index: int
    seed: int
    stats: RunStats
    per_object: dict[str, bool]
    success: float
    #: Why each object's failed attempts failed (the simulator's and operator's reasons).
    failures: dict[str, tuple[str, ...]]


def run_seeds(seed: int, n: int) -> list[tuple[int, int]]:
    """(skill seed, run seed) of the fit's ``n`` simulated participants, from the fit's seed."""
    rng = np.random.default_rng([seed, 12])
    return [(int(rng.integers(2**31)), int(rng.integers(2**31))) for _ in range(n)]


def simulate_calibration_run(
    population: Population,
    index: int,
    skill_seed: int,
    run_seed: int,
    max_sim_time_s: float | None = None,
) -> CalibrationRun:
    """One participant drawn from ``population`` performing the Human condition (α = 1)."""
    from studies.runner import simulate_run

    protocol = load_protocol("riso-2023")
    skill = draw_skill(np.random.default_rng(skill_seed), population)
    log_ = StickLog()
    result = simulate_run(
        protocol, "human", skill, run_seed, on_tick=log_, max_sim_time_s=max_sim_time_s
    )
    stats = teleop_stats(log_.t_s, log_.axes, log_.ee_m)
    failures: dict[str, list[str]] = {}
    for tr in result.trials:
        if not tr.success:
            failures.setdefault(tr.object, []).append(tr.failure_reason or "unknown")
    return CalibrationRun(
        index,
        run_seed,
        stats,
        dict(result.summary().per_object),
        result.success,
        {k: tuple(v) for k, v in failures.items()},
    )


def _job(args: tuple[dict[str, float], int, int, int, float | None]) -> CalibrationRun:
    params, index, skill_seed, run_seed, max_sim_time_s = args
    return simulate_calibration_run(
        Population.from_dict(params), index, skill_seed, run_seed, max_sim_time_s
    )


@dataclass(frozen=True)
class Evaluation:
    """The fit's view of one candidate: the figures, the per-object success and the loss."""

    params: dict[str, float]
    stats: dict[str, float]
    per_object_pct: dict[str, float]
    loss: float
    runs: tuple[CalibrationRun, ...]


def summarise(params: dict[str, float], runs: Sequence[CalibrationRun]) -> Evaluation:
    """Medians over runs (as the data are), success per object over runs, and the loss.

    The loss is the sum of squared residuals, each joystick figure's scaled by its IQR (a
    robust spread of the people's runs) and each object's success by a binomial standard error
    of the paper's 10 participants, so that both data sets weigh by how well they are known.
    """
    stats = {
        name: float(np.median([getattr(r.stats, name) for r in runs])) for name in TELEOP_TARGETS
    }
    per_object = {
        name: 100.0 * float(np.mean([r.per_object.get(name, False) for r in runs]))
        for name in PAPER_HUMAN_SUCCESS
    }
    loss = 0.0
    for name, (target, q1, q3) in TELEOP_TARGETS.items():
        scale = max(q3 - q1, 0.05 * abs(target), 1e-6)
        loss += ((stats[name] - target) / scale) ** 2
    # The objects together weigh as much as the ten joystick figures together.
    object_weight = SUCCESS_WEIGHT * len(TELEOP_TARGETS) / len(PAPER_HUMAN_SUCCESS)
    for name, target_pct in PAPER_HUMAN_SUCCESS.items():
        p = min(max(target_pct / 100.0, 0.1), 0.9)
        se_pct = 100.0 * math.sqrt(p * (1 - p) / 10)
        loss += object_weight * ((per_object[name] - target_pct) / se_pct) ** 2
    return Evaluation(params, stats, per_object, loss, tuple(runs))


def evaluate(
    population: Population,
    seeds: Sequence[tuple[int, int]],
    pool: ProcessPoolExecutor | None,
    max_sim_time_s: float | None = None,
) -> Evaluation:
    """Simulate one Human run per (skill seed, run seed) and summarise them."""
    params = population.as_dict()
    jobs = [(params, i, s, r, max_sim_time_s) for i, (s, r) in enumerate(seeds)]
    runs = list(pool.map(_job, jobs)) if pool is not None else [_job(j) for j in jobs]
    return summarise({k: params[k] for k in FITTED}, runs)


# --- the search --------------------------------------------------------------------------------
def _to_unit(params: dict[str, float]) -> FloatArray:
    """Fitted parameters → the search's coordinates: log scale, 0..1 across the bounds."""
    out = []
    for name in FITTED:
        lo, hi = BOUNDS[name]
        out.append((math.log(params[name]) - math.log(lo)) / (math.log(hi) - math.log(lo)))
    return np.array(out)


def _from_unit(u: FloatArray) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, v in zip(FITTED, np.clip(u, 0.0, 1.0).tolist(), strict=True):
        lo, hi = BOUNDS[name]
        # Rounded so that the frozen file and the search agree exactly on what was evaluated.
        out[name] = round(math.exp(math.log(lo) + v * (math.log(hi) - math.log(lo))), 6)
    return out


def _orthonormal_columns(a: FloatArray) -> FloatArray:
    """The columns of ``a`` made orthonormal, in order (modified Gram-Schmidt, plain floats).

    Not np.linalg.qr: LAPACK's kernels are chosen by CPU and round differently, and the fit's
    first directions must be the same on every machine for ``--seed`` to reproduce the file.
    """
    basis: list[list[float]] = []
    for j in range(a.shape[1]):
        v = [float(x) for x in a[:, j]]
        for u in basis:
            proj = math.fsum(x * y for x, y in zip(u, v, strict=True))
            v = [x - proj * y for x, y in zip(v, u, strict=True)]
        norm = math.sqrt(math.fsum(x * x for x in v))
        if not norm > 1e-12:
            raise ValueError("the random directions are linearly dependent")
        basis.append([x / norm for x in v])
    return np.array(basis, dtype=np.float64).T


def nelder_mead(
    loss: Callable[[FloatArray], float],
    start: FloatArray,
    rng: np.random.Generator,
    *,
    max_evaluations: int,
    step: float = 0.15,
) -> tuple[FloatArray, float]:
    """A plain Nelder-Mead minimiser with a hard evaluation budget (deterministic for ``rng``).

    The first simplex is ``start`` plus ``step`` along each axis of a seeded random rotation,
    so the seed decides the search's first directions; the budget bounds its run time.
    """
    d = start.size
    q = _orthonormal_columns(rng.normal(size=(d, d)))
    points = [start] + [np.clip(start + step * q[:, i], 0.0, 1.0) for i in range(d)]
    used = 0
    values: list[float] = []
    for x in points:
        if used >= max_evaluations:
            break
        values.append(loss(x))
        used += 1
    points = points[: len(values)]
    if len(points) < d + 1:
        best = int(np.argmin(values))
        return points[best], values[best]
    while used < max_evaluations:
        order = np.argsort(values, kind="stable")
        points = [points[i] for i in order]
        values = [values[i] for i in order]
        centroid = np.mean(points[:-1], axis=0)
        worst = points[-1]
        refl = np.clip(centroid + (centroid - worst), 0.0, 1.0)
        f_r = loss(refl)
        used += 1
        if f_r < values[0] and used < max_evaluations:
            exp = np.clip(centroid + 2.0 * (centroid - worst), 0.0, 1.0)
            f_e = loss(exp)
            used += 1
            points[-1], values[-1] = (exp, f_e) if f_e < f_r else (refl, f_r)
        elif f_r < values[-2]:
            points[-1], values[-1] = refl, f_r
        elif used < max_evaluations:
            contr = centroid + 0.5 * (worst - centroid)
            f_c = loss(contr)
            used += 1
            if f_c < values[-1]:
                points[-1], values[-1] = contr, f_c
            else:
                # Shrink toward the best point: only as far as the budget allows.
                for i in range(1, len(points)):
                    if used >= max_evaluations:
                        break
                    points[i] = points[0] + 0.5 * (points[i] - points[0])
                    values[i] = loss(points[i])
                    used += 1
    best = int(np.argmin(values))
    return points[best], values[best]


def _sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


#: The files whose code or data decides what a simulated Human run does (hashed into the
#: output), with ``riso_control/sim/*.py`` and the object catalog. A test checks that every
#: module a run imports is here.
BEHAVIOUR_FILES = (
    "studies/participants.py",
    "studies/calibration.py",
    "studies/protocol.py",
    "studies/riso_2023/protocol.toml",
    "studies/runner.py",
    "riso_control/_floats.py",
    "riso_control/_jit.py",
    "riso_control/backends/base.py",
    "riso_control/backends/sim.py",
    "riso_control/catalog.py",
    "riso_control/controller.py",
    "riso_control/input_mapping.py",
    "riso_control/intent.py",
    "riso_control/kinematics.py",
    "riso_control/physics.py",
    "riso_control/records.py",
    "riso_control/safety.py",
    "riso_control/scene.py",
    "riso_control/station.py",
    "riso_control/trials.py",
)


def _provenance() -> dict[str, Any]:
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    files = sorted(
        [root / f for f in BEHAVIOUR_FILES]
        + sorted((root / "riso_control" / "sim").glob("*.py"))
        + [root / "riso_control" / "data" / "objects.toml"]
    )
    for path in files:
        # A listed file that is gone fails here rather than silently leaving the hash.
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return {"git_commit": commit, "behaviour_sha256": digest.hexdigest()}


def data_hashes() -> dict[str, str]:
    """Hashes of the two data sets as this module holds them, so a changed target shows."""
    teleop = resources.files("studies").joinpath("riso_2023/human-teleop-stats.md")
    return {
        "human_teleop_stats_md_sha256": _sha256_text(teleop.read_text("utf-8")),
        "teleop_targets_sha256": _sha256_text(json.dumps(TELEOP_TARGETS, sort_keys=True)),
        "paper_human_success_sha256": _sha256_text(json.dumps(PAPER_HUMAN_SUCCESS, sort_keys=True)),
    }


def fit_report(ev: Evaluation) -> dict[str, Any]:
    """Residuals per statistic and per object (simulated − target) of one evaluation."""
    stats = {}
    for name, (target, q1, q3) in TELEOP_TARGETS.items():
        sim = ev.stats[name]
        scale = max(q3 - q1, 0.05 * abs(target), 1e-6)
        stats[name] = {
            "target": target,
            "iqr": [q1, q3],
            "simulated": round(sim, 6),
            "residual": round(sim - target, 6),
            "residual_in_iqr": round((sim - target) / scale, 4),
        }
    per_object = {}
    for name, paper in PAPER_HUMAN_SUCCESS.items():
        reasons: dict[str, int] = {}
        for r in ev.runs:
            for why in r.failures.get(name, ()):
                reasons[why] = reasons.get(why, 0) + 1
        sim_pct = ev.per_object_pct[name]
        entry: dict[str, Any] = {
            "paper_pct": paper,
            "simulated_pct": round(sim_pct, 4),
            "residual_pct": round(sim_pct - paper, 4),
            "failed_attempts": dict(sorted(reasons.items())),
        }
        if sim_pct == 0.0 and paper > 0.0:
            entry["note"] = "never delivered by any evaluated participant (see failed_attempts)"
        per_object[name] = entry
    mean_sim = float(np.mean(list(ev.per_object_pct.values())))
    return {
        "loss": round(ev.loss, 6),
        "statistics": stats,
        "per_object": per_object,
        "mean_success_pct": {
            "paper": round(float(np.mean(list(PAPER_HUMAN_SUCCESS.values()))), 4),
            "simulated": round(mean_sim, 4),
        },
    }


def calibrate(
    seed: int,
    budget: Budget = Budget(),
    *,
    workers: int | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> dict[str, Any]:
    """Fit the population on the Human condition; returns the operator-model document.

    Args:
        seed: decides the fit's participants, layouts and the search's first directions.
        budget: how many candidates and runs (the run time grows with their product).
        workers: processes for the runs (default: one per core).
        progress: called with (evaluations done, best loss so far).

    Raises:
        ValueError: a budget count below 1.
    """
    budget.validate()
    rng = np.random.default_rng([seed, 0])
    search_seeds = run_seeds(seed, budget.runs_per_eval)
    final_seeds = run_seeds(seed + 1_000_003, budget.final_runs)
    base = START
    n_workers = workers or os.cpu_count() or 1
    cache: dict[tuple[float, ...], float] = {}
    best: list[float] = [math.inf]

    with ProcessPoolExecutor(max_workers=n_workers) if n_workers > 1 else _NoPool() as pool:
        real_pool = pool if isinstance(pool, ProcessPoolExecutor) else None

        def loss(u: FloatArray) -> float:
            params = _from_unit(u)
            key = tuple(params[k] for k in FITTED)
            if key not in cache:
                ev = evaluate(
                    replace(base, **params), search_seeds, real_pool, budget.max_sim_time_s
                )
                cache[key] = ev.loss
                best[0] = min(best[0], ev.loss)
                log.info(
                    "candidate %d: loss %.3f %s stats %s objects %s",
                    len(cache),
                    ev.loss,
                    params,
                    {k: round(v, 3) for k, v in ev.stats.items()},
                    {k: round(v) for k, v in ev.per_object_pct.items()},
                )
                if progress:
                    progress(len(cache), best[0])
            return cache[key]

        start = {k: float(getattr(base, k)) for k in FITTED}
        u_best, _ = nelder_mead(loss, _to_unit(start), rng, max_evaluations=budget.evaluations)
        fitted = _from_unit(u_best)
        population = replace(base, **fitted)
        # The reported fit: fresh participants and layouts, more of them than in the search.
        final = evaluate(population, final_seeds, real_pool, budget.max_sim_time_s)
    return {
        "model": "studies.participants.SimulatedOperator",
        "condition": "human",
        "description": (
            "Simulated-operator population fitted on the Human condition (alpha = 1) only, "
            "to the RISO lab's joystick statistics and the paper's Table I Human column. "
            "Written by `riso calibrate-operator`; do not edit by hand."
        ),
        "seed": seed,
        "budget": {
            "evaluations": budget.evaluations,
            "runs_per_eval": budget.runs_per_eval,
            "final_runs": budget.final_runs,
            "max_sim_time_s": budget.max_sim_time_s,
        },
        "fitted": list(FITTED),
        "bounds": {k: list(v) for k, v in BOUNDS.items()},
        "start": start,
        "population": population.as_dict(),
        "search": {"candidates_evaluated": len(cache), "best_search_loss": round(best[0], 6)},
        "fit": fit_report(final),
        "final_runs": [
            {
                "index": r.index,
                "seed": r.seed,
                "success": round(r.success, 6),
                "stats": {k: round(v, 6) for k, v in r.stats.as_dict().items()},
            }
            for r in final.runs
        ],
        "final_run_seeds": [list(p) for p in final_seeds],
        "data": data_hashes(),
        "provenance": _provenance(),
    }


class _NoPool:
    """Stands in for a process pool when the fit runs in one process."""

    def __enter__(self) -> _NoPool:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def write_operator_model(doc: dict[str, Any], path: Path) -> None:
    """Write the document as stable, diff-friendly JSON."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2, sort_keys=False, allow_nan=False) + "\n", "utf-8")


def reevaluate(doc: dict[str, Any], indices: Sequence[int]) -> list[CalibrationRun]:
    """Re-run some of a frozen file's final runs from its parameters and seeds (for checks)."""
    population = Population.from_dict(doc["population"])
    seeds = doc["final_run_seeds"]
    cut = doc["budget"].get("max_sim_time_s")
    return [
        simulate_calibration_run(population, i, int(seeds[i][0]), int(seeds[i][1]), cut)
        for i in indices
    ]
