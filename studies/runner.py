"""Run the within-subject protocol with simulated participants, every tick through the controller.

Runs are independent, so a study spreads them over processes. Each run is deterministic for its
seed: the participant's skill, the object layout and every noise draw come from it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from riso_control.controller import Controller
from riso_control.sim.world import SimConfig, Simulator, random_layout
from riso_control.station import SimBackend, Station, StationTick
from studies.analysis import RunSummary, analyze
from studies.metrics import run_metrics, segment_metrics
from studies.participants import SimulatedOperator, Skill, draw_skill
from studies.protocol import Protocol, load_protocol

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TrialResult:
    index: int
    object: str
    grasp: str
    success: bool
    failure_reason: str | None
    started_t_s: float
    ended_t_s: float
    duration_s: float
    distance_m: float
    input_time_s: float
    items_delivered: int
    inferred_grasp: str | None


@dataclass(frozen=True)
class RunResult:
    participant: str
    condition: str
    seed: int
    sim_time_s: float
    ticks: int
    success: float
    grasp_time_s: float
    grasp_distance_m: float
    input_time_s: float
    trials: tuple[TrialResult, ...] = field(default_factory=tuple)

    def summary(self) -> RunSummary:
        per_object: dict[str, bool] = {}
        for t in self.trials:
            per_object[t.object] = per_object.get(t.object, False) or t.success
        return RunSummary(
            participant=self.participant,
            condition=self.condition,
            success=self.success,
            grasp_time_s=self.grasp_time_s,
            grasp_distance_m=self.grasp_distance_m,
            input_time_s=self.input_time_s,
            per_object=per_object,
        )


class TickLog:
    """Per-tick arrays for the metrics, grown in blocks (no per-tick Python objects kept)."""

    def __init__(self, capacity: int = 20_000) -> None:
        self.n = 0
        self.t_s = np.zeros(capacity)
        self.ee_m = np.zeros((capacity, 3))
        self.input_active = np.zeros(capacity, dtype=bool)
        self.over_table = np.zeros(capacity, dtype=bool)

    def add(self, tick: StationTick) -> None:
        if self.n == self.t_s.size:
            grow = self.t_s.size
            self.t_s = np.concatenate([self.t_s, np.zeros(grow)])
            self.ee_m = np.concatenate([self.ee_m, np.zeros((grow, 3))])
            self.input_active = np.concatenate([self.input_active, np.zeros(grow, dtype=bool)])
            self.over_table = np.concatenate([self.over_table, np.zeros(grow, dtype=bool)])
        r = tick.record
        i = self.n
        self.t_s[i] = r.t_s
        self.ee_m[i] = r.ee_m
        self.input_active[i] = r.input_active
        self.over_table[i] = r.over_table
        self.n += 1

    def window(self, t0_s: float, t1_s: float) -> slice:
        lo = int(np.searchsorted(self.t_s[: self.n], t0_s, side="left"))
        hi = int(np.searchsorted(self.t_s[: self.n], t1_s, side="right"))
        return slice(lo, hi)


def participant_skill(study_seed: int, index: int) -> Skill:
    """The skill of participant ``index`` of a study: the same in both of their runs."""
    return draw_skill(np.random.default_rng([study_seed, index, 1]))


def run_seed(study_seed: int, index: int, condition: str) -> int:
    """Seed of one run (layout and noise), distinct per participant and condition."""
    return int(np.random.default_rng([study_seed, index, 2, condition == "shared"]).integers(2**31))


def simulate_run(
    protocol: Protocol,
    condition: str,
    skill: Skill,
    seed: int,
    *,
    participant: str = "P01",
    max_sim_time_s: float | None = None,
    on_tick: Callable[[StationTick], None] | None = None,
) -> RunResult:
    """One participant performing one condition, tick by tick through the real controller.

    Args:
        on_tick: called with every tick (the server uses this to log samples).
    """
    specs = protocol.catalog()
    layout = random_layout(specs, seed)
    sim = Simulator(specs, layout, SimConfig(dt_s=1.0 / protocol.control_rate_hz))
    station = Station(
        SimBackend(sim),
        Controller(protocol.controller_config(condition)),
        trial_timeout_s=protocol.trial_timeout_s,
    )
    rng = np.random.default_rng(seed)
    grasps = {o.name: o.grasp for o in protocol.objects}
    operator = SimulatedOperator(skill, grasps, rng)
    limit_s = max_sim_time_s or protocol.trial_timeout_s * (len(specs) + 2)
    log_ = TickLog()
    while not operator.done and sim.t_s < limit_s:
        tick = station.tick(operator.act(station))
        log_.add(tick)
        if on_tick is not None:
            on_tick(tick)
    if station.segmenter.current is not None:
        station.give_up("run_ended")
    return _result(protocol, condition, participant, seed, sim.t_s, log_, station)


def _result(
    protocol: Protocol,
    condition: str,
    participant: str,
    seed: int,
    sim_time_s: float,
    log_: TickLog,
    station: Station,
) -> RunResult:
    n = log_.n
    trials: list[TrialResult] = []
    for tr in station.segmenter.trials:
        if tr.ended_t_s is None or tr.object is None:
            continue
        w = log_.window(tr.started_t_s, tr.ended_t_s)
        seg = segment_metrics(
            t_s=log_.t_s[w],
            ee_m=log_.ee_m[w],
            input_active=log_.input_active[w],
            over_table=log_.over_table[w],
        )
        trials.append(
            TrialResult(
                index=tr.index,
                object=tr.object,
                grasp=tr.grasp or "",
                success=bool(tr.success),
                failure_reason=tr.failure_reason,
                started_t_s=tr.started_t_s,
                ended_t_s=tr.ended_t_s,
                duration_s=tr.ended_t_s - tr.started_t_s,
                distance_m=seg.distance_m,
                input_time_s=seg.input_time_s,
                items_delivered=tr.items_delivered,
                inferred_grasp=tr.inferred[1] if tr.inferred else None,
            )
        )
    n_objects = len(protocol.objects)
    delivered = {t.object for t in trials if t.success}
    metrics = run_metrics(
        t_s=log_.t_s[:n],
        ee_m=log_.ee_m[:n],
        input_active=log_.input_active[:n],
        over_table=log_.over_table[:n],
        n_objects=n_objects,
        n_success=len(delivered),
    )
    return RunResult(
        participant=participant,
        condition=condition,
        seed=seed,
        sim_time_s=sim_time_s,
        ticks=n,
        success=metrics.success,
        grasp_time_s=metrics.grasp_time_s,
        grasp_distance_m=metrics.grasp_distance_m,
        input_time_s=metrics.input_time_s,
        trials=tuple(trials),
    )


@dataclass(frozen=True)
class RunJob:
    protocol_name: str
    participant_index: int
    condition: str
    study_seed: int


def _run_job(job: RunJob) -> RunResult:
    protocol = load_protocol(job.protocol_name)
    skill = participant_skill(job.study_seed, job.participant_index)
    return simulate_run(
        protocol,
        job.condition,
        skill,
        run_seed(job.study_seed, job.participant_index, job.condition),
        participant=f"P{job.participant_index + 1:02d}",
    )


def study_jobs(protocol: Protocol, participants: int, seed: int) -> list[RunJob]:
    """Every run of the study, in each participant's counterbalanced order."""
    return [
        RunJob(protocol.name, i, condition, seed)
        for i in range(participants)
        for condition in protocol.condition_order(i)
    ]


def simulate_study(
    participants: int,
    seed: int,
    *,
    protocol_name: str = "riso-2023",
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, Any], list[RunResult]]:
    """The whole within-subject study; returns the results JSON and every run.

    Args:
        workers: processes to spread the runs over (default: one per core).
        progress: called with (runs done, runs total) as runs finish.
    """
    if participants < 1:
        raise ValueError("need at least one participant")
    protocol = load_protocol(protocol_name)
    jobs = study_jobs(protocol, participants, seed)
    n_workers = workers or os.cpu_count() or 1
    results: list[RunResult] = []
    if n_workers <= 1 or len(jobs) == 1:
        for i, job in enumerate(jobs):
            results.append(_run_job(job))
            if progress:
                progress(i + 1, len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=n_workers) as pool:
            # Longest-first is not known in advance; submission order keeps results stable.
            futures = [pool.submit(_run_job, job) for job in jobs]
            for i, fut in enumerate(futures):
                results.append(fut.result())
                if progress:
                    progress(i + 1, len(jobs))
    objects = [{"name": o.name, "grasp": o.grasp} for o in protocol.objects]
    summary = analyze(
        [r.summary() for r in results], objects=objects, conditions=protocol.conditions
    )
    return summary, results


def runs_table(results: Sequence[RunResult]) -> str:
    lines = ["participant  condition  success  grasp_time_s  grasp_distance_m  input_time_s"]
    for r in results:
        lines.append(
            f"{r.participant:<12} {r.condition:<10} {r.success:7.3f}  {r.grasp_time_s:12.2f}  "
            f"{r.grasp_distance_m:16.3f}  {r.input_time_s:12.2f}"
        )
    return "\n".join(lines)
