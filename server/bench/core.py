"""Benchmarks of the core: belief update + assistance, one controller tick, the simulator.

Each returns a list of ``Figure`` records; ``riso bench`` prints them. Medians throughout, since a
shared machine's mean is dominated by whatever else runs on it.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from riso_control import intent
from riso_control.catalog import load_catalog
from riso_control.controller import Controller, ControllerConfig
from riso_control.input_mapping import GamepadSnapshot, InputMapping
from riso_control.records import RobotCommand
from riso_control.scene import random_layout
from riso_control.sim.world import Simulator


@dataclass(frozen=True)
class Figure:
    name: str
    value: float
    unit: str

    def line(self) -> str:
        return f"{self.name}: {self.value:.6g} {self.unit}"


def median_us(fn: Callable[[], object], *, repeats: int = 2000, warmup: int = 50) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples) * 1e6


def _loop_update_and_assist(
    belief: list[list[float]],
    targets: list[list[list[float]]],
    pos: list[list[float]],
    nxt: list[list[float]],
    beta: float,
) -> tuple[list[list[float]], list[float]]:
    """The same maths as ``update_belief`` + ``assist_action``, as a plain Python loop.

    This is the reference the compiled per-tick path is measured against (and tested against).
    """
    import math

    n, g = len(belief), len(belief[0])
    logs = [[0.0] * g for _ in range(n)]
    best = -math.inf
    for o in range(n):
        for k in range(g):
            d_now = sum((targets[o][k][i] - pos[k][i]) ** 2 for i in range(3))
            d_next = sum((targets[o][k][i] - nxt[k][i]) ** 2 for i in range(3))
            v = math.log(belief[o][k]) + beta * (d_now - d_next) if belief[o][k] > 0 else -math.inf
            logs[o][k] = v
            best = max(best, v)
    total = 0.0
    post = [[0.0] * g for _ in range(n)]
    for o in range(n):
        for k in range(g):
            post[o][k] = math.exp(logs[o][k] - best)
            total += post[o][k]
    a_r = [0.0, 0.0, 0.0]
    for o in range(n):
        for k in range(g):
            post[o][k] /= total
            for i in range(3):
                a_r[i] += post[o][k] * (targets[o][k][i] - pos[k][i])
    return post, a_r


def _intent_case(n_objects: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    belief = intent.uniform_prior(n_objects, [1.0, 1.0, 1.0])
    targets = rng.uniform([0.3, -0.3, 0.0], [0.7, 0.3, 0.1], size=(n_objects, 3, 3))
    pos = rng.uniform([0.3, -0.3, 0.2], [0.7, 0.3, 0.4], size=(3, 3))
    nxt = pos + np.array([0.001, 0.0, -0.001])
    return belief, targets, pos, nxt


def bench_intent() -> list[Figure]:
    figures: list[Figure] = []
    for n in (15, 500):
        belief, targets, pos, nxt = _intent_case(n)

        def per_tick(
            belief: np.ndarray = belief,
            targets: np.ndarray = targets,
            pos: np.ndarray = pos,
            nxt: np.ndarray = nxt,
        ) -> object:
            # The controller's per-tick path (compiled kernels, no input checks) against the
            # same maths in plain Python below.
            b = intent.posterior_unchecked(belief, targets, pos, nxt, 100.0)
            return intent.assist_unchecked(b, targets, pos)

        lists = (belief.tolist(), targets.tolist(), pos.tolist(), nxt.tolist())

        def looped(lists: tuple[list, list, list, list] = lists) -> object:  # type: ignore[type-arg]
            return _loop_update_and_assist(*lists, 100.0)

        repeats = 2000 if n == 15 else 300
        v_us = median_us(per_tick, repeats=repeats)
        l_us = median_us(looped, repeats=max(50, repeats // 10), warmup=5)
        figures.append(Figure(f"intent_{n}x3_us", v_us, "us"))
        figures.append(Figure(f"intent_loop_ratio_{n}x3", l_us / v_us, "x"))
    return figures


def bench_tick() -> list[Figure]:
    specs = load_catalog()
    sim = Simulator(specs, random_layout(specs, 1))
    controller = Controller(ControllerConfig(mode="shared"))
    controller.set_objects(sim.object_views())
    mapping = InputMapping()
    snap = GamepadSnapshot((0.3, -0.8, 0.0, 0.2), (0.0,) * 17)
    command = mapping.map(snap, None, 0.01)
    state = sim.state()

    def tick() -> object:
        return controller.tick(state, command)

    return [Figure("tick_15_us", median_us(tick, repeats=3000), "us")]


def _sweep_commands(sim: Simulator, seconds: float) -> list[RobotCommand]:
    """Commands that take the hand down onto each object in turn and back up (human mode)."""
    from riso_control.input_mapping import OperatorCommand

    controller = Controller(ControllerConfig(mode="human"))
    controller.set_objects(sim.object_views())
    views = sim.object_views()
    waypoints: list[np.ndarray] = []
    for v in views:
        top = v.centre_m + np.array([0.0, 0.0, 0.5 * v.height_m])
        waypoints += [top + np.array([0.0, 0.0, 0.08]), top + np.array([0.0, 0.0, -0.002])]
        waypoints.append(top + np.array([0.0, 0.0, 0.08]))
    commands: list[RobotCommand] = []
    w = 0
    for _ in range(int(seconds / sim.config.dt_s)):
        pad = sim.grasp_positions[1]
        err = waypoints[w % len(waypoints)] - pad
        if float(np.linalg.norm(err)) < 0.004:
            w += 1
        velocity = np.clip(3.0 * err, -0.15, 0.15)
        command, _ = controller.tick(sim.state(), OperatorCommand(velocity, True))
        commands.append(command)
        sim.apply(command)
        sim.step()
    return commands


def bench_sim_contact(sim_seconds: float = 60.0) -> list[Figure]:
    """Simulated seconds per wall second of ``Simulator.step`` in constant contact (worst case).

    The commands come from a sweep that presses the pad onto every object in turn, so the
    contact and adhesion code runs nearly every step.
    """
    specs = load_catalog()
    layout = random_layout(specs, 1)
    commands = _sweep_commands(Simulator(specs, layout), sim_seconds)
    sim = Simulator(specs, layout)
    steps = []
    for command in commands:
        sim.apply(command)
        t0 = time.perf_counter()
        sim.step()
        steps.append(time.perf_counter() - t0)
    return [Figure("sim_contact_realtime_factor", sim.config.dt_s / statistics.median(steps), "x")]
