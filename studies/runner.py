"""Run the within-subject protocol with simulated participants, every tick through the controller.

Runs are independent, so a study spreads them over processes. Each run is deterministic for its
seed: the participant's skill, the object layout and every noise draw come from it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from riso_control.backends.sim import SimBackend
from riso_control.controller import Controller, TickRecord
from riso_control.scene import random_layout
from riso_control.sim.world import SimConfig, Simulator
from riso_control.station import Station, StationTick
from studies.analysis import RunSummary, analyze, summarize_replications
from studies.metrics import run_metrics, segment_metrics
from studies.participants import Population, SimulatedOperator, Skill, draw_skill
from studies.protocol import Protocol, load_protocol
from studies.provenance import study_provenance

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
    #: The arm of the study this run belongs to: its condition, or ``human_a``/``human_b`` in
    #: an A/A study.
    arm: str = ""

    def summary(self) -> RunSummary:
        per_object: dict[str, bool] = {}
        for t in self.trials:
            per_object[t.object] = per_object.get(t.object, False) or t.success
        return RunSummary(
            participant=self.participant,
            condition=self.arm or self.condition,
            success=self.success,
            grasp_time_s=self.grasp_time_s,
            grasp_distance_m=self.grasp_distance_m,
            input_time_s=self.input_time_s,
            per_object=per_object,
        )


class TickLog:
    """Chosen ``TickRecord`` fields of every tick, one numpy column per field under the field's
    own name, grown in blocks (no per-tick Python objects kept). By default the fields the
    metrics read.

    Args:
        names: fixed-shape numeric or boolean ``TickRecord`` fields.
        capacity: ticks held before the first growth.

    Raises:
        ValueError: for a name that is not such a field, or a capacity below 1.
    """

    METRIC_FIELDS: tuple[str, ...] = ("t_s", "ee_m", "input_active", "over_table")

    def __init__(self, names: Sequence[str] = METRIC_FIELDS, capacity: int = 20_000) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1 tick, got {capacity}")
        # Each column takes the shape and type of its field in the "no run yet" record.
        empty = TickRecord.empty()
        record_fields = {f.name for f in fields(TickRecord)}
        self._columns: dict[str, npt.NDArray[Any]] = {}
        for name in names:
            value = np.asarray(getattr(empty, name)) if name in record_fields else None
            if value is None or value.dtype.kind not in "biuf" or 0 in value.shape:
                raise ValueError(f"{name!r} is not a fixed-shape numeric TickRecord field")
            self._columns[name] = np.zeros((capacity, *value.shape), dtype=value.dtype)
        self._capacity = capacity
        self.n = 0

    def add(self, tick: StationTick) -> None:
        i = self.n
        if i == self._capacity:
            self._columns = {
                name: np.concatenate([column, np.zeros_like(column)])
                for name, column in self._columns.items()
            }
            self._capacity *= 2
        r = tick.record
        for name, column in self._columns.items():
            column[i] = getattr(r, name)
        self.n = i + 1

    def column(self, name: str) -> npt.NDArray[Any]:
        """The field ``name`` of every tick so far, shape (n, *field shape)."""
        return self._columns[name][: self.n]

    def window(self, t0_s: float, t1_s: float) -> slice:
        t_s = self.column("t_s")
        lo = int(np.searchsorted(t_s, t0_s, side="left"))
        hi = int(np.searchsorted(t_s, t1_s, side="right"))
        return slice(lo, hi)


def participant_skill(study_seed: int, index: int, population: Population | None = None) -> Skill:
    """The skill of participant ``index`` of a study: the same in both of their runs.

    Drawn from ``population`` (default: the committed riso-2023 operator model).
    """
    return draw_skill(np.random.default_rng([study_seed, index, 1]), population)


def run_seed(study_seed: int, index: int, condition: str, *, arm_index: int | None = None) -> int:
    """Seed of one run (layout and noise), distinct per participant and arm.

    Args:
        arm_index: 0 for a study's first arm, 1 for its second; by default 1 for ``"shared"`` and
            0 otherwise (the seeds of a Human vs Shared study, unchanged since they were first
            drawn). An A/A study passes it explicitly, so that its two arms get different seeds.
    """
    arm = int(condition == "shared") if arm_index is None else arm_index
    if arm not in (0, 1):
        raise ValueError(f"arm_index must be 0 or 1, got {arm_index!r}")
    return int(np.random.default_rng([study_seed, index, 2, arm]).integers(2**31))


def simulate_run(
    protocol: Protocol,
    condition: str,
    skill: Skill,
    seed: int,
    *,
    participant: str = "P01",
    max_sim_time_s: float | None = None,
    station: Station | None = None,
    on_tick: Callable[[StationTick], None] | None = None,
) -> RunResult:
    """One participant performing one condition, tick by tick through the real controller.

    The one simulated-run loop: ``riso simulate-study`` and the dashboard's "simulate"
    (``POST /api/runs/{id}/simulate``) both run it, so the same skill, seed and layout give the
    same run in both.

    Args:
        seed: the run's seed: the object layout (unless ``station`` is given) and every noise
            draw of the simulated operator come from it.
        station: the station to drive, on a ``SimBackend`` (the server passes the one it built
            for the run); default a fresh simulator with ``random_layout(catalog, seed)``.
        on_tick: called with every tick (the server records samples through it). When a trial
            is still open at the end, it is given up and one more tick, with no input, reports
            the ended trial to ``on_tick``; that tick is not part of the returned metrics.
    """
    if station is None:
        specs = protocol.catalog()
        layout = random_layout(specs, seed)
        sim = Simulator(specs, layout, SimConfig(dt_s=1.0 / protocol.control_rate_hz))
        station = Station(
            SimBackend(sim),
            Controller(protocol.controller_config(condition)),
            trial_timeout_s=protocol.trial_timeout_s,
        )
    if not isinstance(station.backend, SimBackend):
        raise ValueError("a simulated run needs a station on the simulator (SimBackend)")
    sim = station.backend.sim
    rng = np.random.default_rng(seed)
    grasps = {o.name: o.grasp for o in protocol.objects}
    operator = SimulatedOperator(skill, grasps, rng)
    limit_s = max_sim_time_s or protocol.trial_timeout_s * (len(protocol.catalog()) + 2)
    log_ = TickLog()
    while not operator.done and sim.t_s < limit_s:
        tick = station.tick(operator.act(station))
        log_.add(tick)
        if on_tick is not None:
            on_tick(tick)
    if station.segmenter.current is not None:
        station.give_up("run_ended")
        if on_tick is not None:
            on_tick(station.tick(None))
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
            t_s=log_.column("t_s")[w],
            ee_m=log_.column("ee_m")[w],
            input_active=log_.column("input_active")[w],
            over_table=log_.column("over_table")[w],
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
        t_s=log_.column("t_s"),
        ee_m=log_.column("ee_m"),
        input_active=log_.column("input_active"),
        over_table=log_.column("over_table"),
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
class StudyDesign:
    """Which two arms a simulated study compares, and how their runs draw their randomness.

    Attributes:
        conditions: The protocol conditions of the two arms, the baseline first. Differences are
            reported as first − second (the paper's Human − Shared). Equal conditions make an A/A
            study: the same controller in both arms, each run with its own seed and layout, so
            that any difference between the arms is chance.
        common_random_numbers: Give a participant's two runs the same seed, hence the same
            object layout and the same stream of operator noise draws (common random numbers).
            It is a variance-reduction choice: the arms differ only by the controller, so fewer
            participants detect a given effect, but the study no longer samples the layout
            variation a real study has. Off by default, as a real study runs (a fresh random
            layout per run).
    """

    conditions: tuple[str, str] = ("human", "shared")
    common_random_numbers: bool = False

    @property
    def arms(self) -> tuple[str, str]:
        """The arms' names in the results: the conditions, or ``<c>_a`` and ``<c>_b`` (A/A)."""
        first, second = self.conditions
        return (first, second) if first != second else (f"{first}_a", f"{second}_b")

    def check(self, protocol: Protocol) -> None:
        """Raises ``ValueError`` naming the condition when an arm is not in the protocol."""
        if len(self.conditions) != 2:
            raise ValueError(f"a study compares two conditions, got {list(self.conditions)}")
        for condition in self.conditions:
            if condition not in protocol.conditions:
                raise ValueError(
                    f"condition {condition!r} is not in protocol {protocol.name!r}; "
                    f"known: {', '.join(protocol.conditions)}"
                )

    def as_dict(self) -> dict[str, Any]:
        return {
            "arms": dict(zip(self.arms, self.conditions, strict=True)),
            "common_random_numbers": self.common_random_numbers,
        }


@dataclass(frozen=True)
class RunJob:
    """One run to simulate: picklable, so that a process pool can take it."""

    protocol_name: str
    participant_index: int
    condition: str
    study_seed: int
    arm: str = ""
    seed: int | None = None
    replication: int = 0


def _run_job(job: RunJob) -> RunResult:
    protocol = _cached_protocol(job.protocol_name)
    skill = participant_skill(job.study_seed, job.participant_index, protocol.population())
    seed = job.seed
    if seed is None:
        seed = run_seed(job.study_seed, job.participant_index, job.condition)
    result = simulate_run(
        protocol,
        job.condition,
        skill,
        seed,
        participant=f"P{job.participant_index + 1:02d}",
    )
    return replace(result, arm=job.arm or job.condition)


_PROTOCOLS: dict[str, Protocol] = {}


def _cached_protocol(name: str) -> Protocol:
    # A worker process runs many jobs of one protocol; parsing it (and its catalog) once is
    # enough. Protocol is frozen, so sharing one instance is safe.
    if name not in _PROTOCOLS:
        _PROTOCOLS[name] = load_protocol(name)
    return _PROTOCOLS[name]


def study_jobs(
    protocol: Protocol,
    participants: int,
    seed: int,
    design: StudyDesign = StudyDesign(),
    *,
    replication: int = 0,
    protocol_ref: str | None = None,
) -> list[RunJob]:
    """Every run of one study, in each participant's counterbalanced order.

    Even roster positions run the second arm first, odd ones the first arm first (as
    :meth:`Protocol.condition_order` does for Human vs Shared).

    Args:
        protocol_ref: What the workers load the protocol from: a shipped protocol's name or a
            protocol file's path (default ``protocol.name``, a shipped protocol).
    """
    design.check(protocol)
    jobs: list[RunJob] = []
    for i in range(participants):
        order = (1, 0) if i % 2 == 0 else (0, 1)
        for arm_index in order:
            condition = design.conditions[arm_index]
            seed_arm = 0 if design.common_random_numbers else arm_index
            jobs.append(
                RunJob(
                    protocol_ref or protocol.name,
                    i,
                    condition,
                    seed,
                    arm=design.arms[arm_index],
                    seed=run_seed(seed, i, condition, arm_index=seed_arm),
                    replication=replication,
                )
            )
    return jobs


def run_jobs(
    jobs: Sequence[RunJob],
    *,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[RunResult]:
    """Simulate every job, spread over one pool of processes; results in the jobs' order.

    One pool serves every job given (all replications of a power study), so no core idles while
    the last runs of one study finish before the next study starts.
    """
    n_workers = workers or os.cpu_count() or 1
    results: list[RunResult] = []
    if n_workers <= 1 or len(jobs) == 1:
        for i, job in enumerate(jobs):
            results.append(_run_job(job))
            if progress:
                progress(i + 1, len(jobs))
        return results
    with ProcessPoolExecutor(max_workers=n_workers) as pool:
        futures = [pool.submit(_run_job, job) for job in jobs]
        for done, _ in enumerate(as_completed(futures), start=1):
            if progress:
                progress(done, len(jobs))
        results = [fut.result() for fut in futures]
    return results


def _analyze_runs(
    protocol: Protocol, design: StudyDesign, runs: Sequence[RunResult]
) -> dict[str, Any]:
    objects = [{"name": o.name, "grasp": o.grasp} for o in protocol.objects]
    return analyze([r.summary() for r in runs], objects=objects, conditions=design.arms)


def simulate_study(
    participants: int,
    seed: int,
    *,
    protocol_name: str = "riso-2023",
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    design: StudyDesign = StudyDesign(),
) -> tuple[dict[str, Any], list[RunResult]]:
    """The whole within-subject study; returns the results JSON and every run.

    Args:
        workers: processes to spread the runs over (default: one per core).
        progress: called with (runs done, runs total) as runs finish.
        design: the two arms and how their runs are seeded (default Human vs Shared, a fresh
            layout per run).
    """
    results, replications = simulate_replications(
        participants,
        seed,
        1,
        protocol_name=protocol_name,
        workers=workers,
        progress=progress,
        design=design,
    )
    results.pop("replications")
    return results, replications[0]


def simulate_replications(
    participants: int,
    seed: int,
    replications: int,
    *,
    protocol_name: str = "riso-2023",
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    design: StudyDesign = StudyDesign(),
) -> tuple[dict[str, Any], list[list[RunResult]]]:
    """K independent studies with seeds ``seed … seed + K − 1``, all runs in one process pool.

    Returns:
        The results JSON (the §5 fields of the first replication, its ``design``, a
        ``replications`` object summarising all K, and ``provenance``) and each replication's
        runs.

    Raises:
        ValueError: fewer than one participant or replication, or an arm not in the protocol.
    """
    if participants < 1:
        raise ValueError("need at least one participant")
    if replications < 1:
        raise ValueError("need at least one replication")
    protocol = load_protocol(protocol_name)
    design.check(protocol)
    jobs = [
        job
        for r in range(replications)
        for job in study_jobs(
            protocol, participants, seed + r, design, replication=r, protocol_ref=protocol_name
        )
    ]
    runs = run_jobs(jobs, workers=workers, progress=progress)
    per_replication: list[list[RunResult]] = [[] for _ in range(replications)]
    for job, run in zip(jobs, runs, strict=True):
        per_replication[job.replication].append(run)
    analyses = [_analyze_runs(protocol, design, rs) for rs in per_replication]
    results = dict(analyses[0])
    results["design"] = {**design.as_dict(), "seed": seed}
    results["replications"] = summarize_replications(analyses)
    results["provenance"] = study_provenance(
        protocol, design.conditions, protocol_ref=protocol_name
    )
    return results, per_replication


def runs_table(results: Sequence[RunResult]) -> str:
    lines = ["participant  condition  success  grasp_time_s  grasp_distance_m  input_time_s"]
    for r in results:
        lines.append(
            f"{r.participant:<12} {r.condition:<10} {r.success:7.3f}  {r.grasp_time_s:12.2f}  "
            f"{r.grasp_distance_m:16.3f}  {r.input_time_s:12.2f}"
        )
    return "\n".join(lines)
