"""The paper's Shared mode: it acts on a released stick, and near contact it aligns, holds and
regulates the pad's contact force while the operator changes the pressure.

The grasp-phase tests run in the simulator, whose arm is compliant and whose pad seal peels
when it slides: the operator's hand drifts (a small constant stick deflection, as a hand does
while the other thumb presses a bumper) while they step the pressure down to −13 psi.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest

from riso_control.catalog import by_name, load_catalog
from riso_control.controller import Controller, ControllerConfig
from riso_control.input_mapping import OperatorCommand
from riso_control.physics import PadParams
from riso_control.safety import SafetyEnvelope
from riso_control.sim import Placement, Simulator, random_layout
from tests.riso_control.shared_trace import PIN, trace
from tests.riso_control.simdrive import Driver

FloatArray = npt.NDArray[np.float64]
SPECS = load_catalog()
LAYOUT = random_layout(SPECS, 11)
DT_S = 0.01
#: The operator's hand drifting while a thumb presses a bumper [m/s], base frame.
DRIFT_MPS = np.array([0.006, -0.004, 0.0])
#: Bounds the grasp phase keeps while the pressure steps: the pad's horizontal error [m], and
#: the contact force [N] around the 15 N setpoint.
HOLD_ERROR_M = 0.003
FORCE_BAND_N = (10.0, 20.0)
#: A prior that makes pad 1 the block's likely grasp: which pad the belief picks is Eq. 6's
#: business (tested in test_intent.py); here the grasp phase is.
PAD_1_PRIOR = {"soft": (0.1, 0.6, 0.3), "rigid": (0.8, 0.1, 0.1)}


def _tick(sim: Simulator, ctl: Controller, cmd: OperatorCommand, n: int = 1) -> None:
    for _ in range(n):
        robot_cmd, _ = ctl.tick(sim.state(), cmd)
        sim.apply(robot_cmd)
        sim.step()


def _stick(v: tuple[float, float, float] | FloatArray, **kw: float) -> OperatorCommand:
    v = np.asarray(v, dtype=np.float64)
    return OperatorCommand(v, bool(np.any(v)), **kw)  # type: ignore[arg-type]


# --- a released stick ----------------------------------------------------------------------------
def _reach_then_release(mode: str) -> tuple[Simulator, Controller, float, float, FloatArray]:
    """Drive toward an object for 1.2 s, then let go (fresh zero input) for 1 s.

    Returns the simulator, the controller, the inferred grasp frame's distance to its target
    when the stick was released and 1 s later, and the joint position at the release.
    """
    sim = Simulator(SPECS, LAYOUT)
    ctl = Controller(ControllerConfig(mode=mode))  # type: ignore[arg-type]
    ctl.set_objects(sim.object_views())
    _tick(sim, ctl, _stick((0.08, 0.03, -0.06)), 120)
    o, g = divmod(int(ctl.belief.argmax()), ctl.belief.shape[1])
    before = float(np.linalg.norm(ctl.targets[o, g] - sim.grasp_positions[g]))
    q_release = sim.q.copy()
    released = OperatorCommand(np.zeros(3), False)
    assert released.fresh and not released.active
    _tick(sim, ctl, released, 100)
    assert divmod(int(ctl.belief.argmax()), ctl.belief.shape[1]) == (o, g)
    after = float(np.linalg.norm(ctl.targets[o, g] - sim.grasp_positions[g]))
    return sim, ctl, before, after, q_release


def test_with_the_stick_released_shared_moves_toward_the_most_likely_target() -> None:
    sim, _ctl, before, after, q_release = _reach_then_release("shared")
    # At α = 0.5 the robot's share moves it at up to 4 cm/s: in 1 s at least 2 cm closer.
    assert after < before - 0.02
    assert not np.array_equal(sim.q, q_release)


def test_with_the_stick_released_human_does_not_move() -> None:
    sim, _ctl, before, after, q_release = _reach_then_release("human")
    np.testing.assert_array_equal(sim.q, q_release)
    assert after == pytest.approx(before, abs=1e-9)


def test_stale_input_stops_the_assisting_robot_at_once() -> None:
    sim = Simulator(SPECS, LAYOUT)
    ctl = Controller(ControllerConfig())
    ctl.set_objects(sim.object_views())
    _tick(sim, ctl, _stick((0.08, 0.03, -0.06)), 120)
    _tick(sim, ctl, OperatorCommand(np.zeros(3), False), 20)  # assisting on its own
    robot_cmd, rec = ctl.tick(sim.state(), OperatorCommand.idle())
    np.testing.assert_array_equal(robot_cmd.dq_radps, np.zeros(7))
    np.testing.assert_array_equal(rec.a, np.zeros(3))


# --- α gating -----------------------------------------------------------------------------------
def test_alpha_gating_gives_the_robot_no_share_until_the_belief_clears_the_gate() -> None:
    sim = Simulator(SPECS, LAYOUT)
    ctl = Controller(ControllerConfig(alpha_gating=True))
    ctl.set_objects(sim.object_views())
    n_objects = len(ctl.object_names)
    gate = 1.0 / n_objects + 0.2
    _, rec = ctl.tick(sim.state(), OperatorCommand(np.zeros(3), False))
    assert rec.belief.sum(axis=1).max() < gate
    assert rec.alpha == 1.0
    np.testing.assert_array_equal(rec.a, np.zeros(3))  # a released stick, the gate closed
    opened = None
    for k in range(300):
        _robot_cmd, rec = ctl.tick(sim.state(), _stick((0.08, 0.03, -0.06)))
        sim.apply(_robot_cmd)
        sim.step()
        top = float(rec.belief.sum(axis=1).max())
        assert (rec.alpha == 0.5) == (top > gate), (k, top, rec.alpha)
        if top > gate and opened is None:
            opened = k
    assert opened is not None


# --- the grasp phase in the simulator -----------------------------------------------------------
@dataclass
class PressTrace:
    horizontal_error_m: list[float]
    force_n: list[float]
    pressure_psi: list[float]
    seal_share: float
    lifted: bool


def _block_under_pad() -> tuple[Simulator, float]:
    block = by_name(SPECS)["Wooden Block"]
    sim = Simulator((block,), [Placement(block.name, 0.5, -0.05, 0.0)])
    # Bring pad 1 4 cm above the block's top, a little off to the side (1 cm), as an operator
    # leaves it before the last approach.
    drive = Driver(sim)
    top = block.height_m
    tcp = sim.grasp_positions[0]
    pad = sim.grasp_positions[1]
    drive.move("rigid", (tcp[0] + 0.5 - pad[0] + 0.01, tcp[1] - 0.05 - pad[1], top + 0.06))
    return sim, top


def _press_and_step_pressure(shared: bool) -> PressTrace:
    """Come down onto the block with pad 1, step the pressure to −13 psi in 2 psi presses every
    0.3 s with the hand drifting, then lift 5 cm."""
    sim, _top = _block_under_pad()
    ctl = Controller(ControllerConfig(mode="shared" if shared else "human", kind_prior=PAD_1_PRIOR))
    ctl.set_objects(sim.object_views())
    centre = np.array([0.5, -0.05])
    if shared:
        # A nudge down tells the robot which pad; then the stick is let go and it goes on.
        _tick(sim, ctl, _stick((0.0, 0.0, -0.05)), 30)
        _tick(sim, ctl, OperatorCommand(np.zeros(3), False), 800)
    else:
        # The operator centres the pad by eye and presses down until the pad feels firm.
        for _ in range(600):
            err = centre - sim.grasp_positions[1, :2]
            v = np.array([*(3.0 * err), -0.02 if sim.contact_force_n < 4.0 else 0.0])
            _tick(sim, ctl, _stick(v))
    errors, forces, pressures = [], [], []
    before = sim.pad_seal_m2(0)
    for _press in range(7):
        for k in range(30):
            d_p = -2.0 if k == 0 else 0.0
            _tick(sim, ctl, _stick(DRIFT_MPS, d_pressure_psi=d_p))
            errors.append(float(np.linalg.norm(sim.grasp_positions[1, :2] - centre)))
            forces.append(sim.contact_force_n)
            pressures.append(sim.pressure_psi)
    seal = sim.pad_seal_m2(0) / before if before > 0 else 0.0
    _tick(sim, ctl, _stick((0.0, 0.0, 0.08)), 100)
    lifted = sim.status_of("Wooden Block") == "held"
    return PressTrace(errors, forces, pressures, seal, lifted)


def test_shared_holds_alignment_and_contact_force_while_the_pressure_steps() -> None:
    run = _press_and_step_pressure(shared=True)
    assert min(run.pressure_psi) < -12.0  # the pressure did step all the way down
    assert max(run.horizontal_error_m) <= HOLD_ERROR_M
    lo, hi = FORCE_BAND_N
    assert lo <= min(run.force_n) and max(run.force_n) <= hi
    # The hold leaves the pad about v/k = 1.8 mm off at α = 0.5: 0.8 mm beyond the foam's
    # elastic shear, which peels a fifth of the locked seal; the rest lifts the block.
    assert run.seal_share > 0.75
    assert run.lifted


def test_human_with_the_same_drift_slides_and_loses_the_seal() -> None:
    run = _press_and_step_pressure(shared=False)
    assert max(run.horizontal_error_m) > 3 * HOLD_ERROR_M
    assert run.seal_share < 0.5
    shared = _press_and_step_pressure(shared=True)
    assert run.seal_share < shared.seal_share


def test_after_lift_off_the_operator_carries_alone() -> None:
    sim, _top = _block_under_pad()
    ctl = Controller(ControllerConfig(kind_prior=PAD_1_PRIOR))
    ctl.set_objects(sim.object_views())
    _tick(sim, ctl, _stick((0.0, 0.0, -0.05)), 30)
    _tick(sim, ctl, OperatorCommand(np.zeros(3), False), 800)
    for _ in range(7):
        _tick(sim, ctl, OperatorCommand(np.zeros(3), False, d_pressure_psi=-2.0))
        _tick(sim, ctl, OperatorCommand(np.zeros(3), False), 29)
    _, rec = ctl.tick(sim.state(), OperatorCommand(np.zeros(3), False))
    assert rec.assist_phase == "grasp"
    up = _stick((0.03, 0.0, 0.08))
    _tick(sim, ctl, up, 80)
    _, rec = ctl.tick(sim.state(), up)
    assert sim.status_of("Wooden Block") == "held"
    assert rec.assist_phase == "carry" and rec.alpha == 1.0
    np.testing.assert_allclose(rec.a, rec.a_h, atol=1e-12)


# --- the conservative variant and bad configuration -------------------------------------------
def test_the_conservative_variant_behaves_as_the_system_did_before() -> None:
    pinned = json.loads(PIN.read_text())
    now = trace(ControllerConfig.conservative())
    for key, values in pinned.items():
        np.testing.assert_allclose(np.array(now[key]), np.array(values), rtol=0, atol=1e-12)
    # And what made it conservative: no motion on a released stick, no help once gripping.
    alpha = np.array(now["alpha"])
    assert (alpha == 1.0).any() and (alpha == 0.5).any()


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"contact_force_setpoint_n": 25.0}, "max_down_force_n"),
        ({"contact_force_setpoint_n": float("nan")}, "contact_force_setpoint_n"),
        ({"contact_force_gain_mps_per_n": -0.002}, "contact_force_gain_mps_per_n"),
        ({"align_gain_per_s": 0.0}, "align_gain_per_s"),
        ({"grasp_phase_radius_m": float("inf")}, "grasp_phase_radius_m"),
        ({"alpha": float("nan")}, "alpha"),
        ({"alpha_gate_margin": 1.0}, "alpha_gate_margin"),
        ({"pad_hover_m": -0.01}, "pad_hover_m"),
        ({"envelope": SafetyEnvelope(max_down_force_n=12.0)}, "max_down_force_n"),
    ],
)
def test_bad_controller_values_give_clear_errors(changes: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ControllerConfig(**changes)  # type: ignore[arg-type]


def test_unknown_variant_is_refused_and_the_conservative_keeps_its_own_force_guard() -> None:
    with pytest.raises(ValueError, match="shared variant"):
        ControllerConfig.preset("bold")
    # The conservative variant has no force controller: a lower guard is fine for it.
    cfg = ControllerConfig.conservative(envelope=SafetyEnvelope(max_down_force_n=12.0))
    assert not cfg.grasp_assist and cfg.assist_only_with_input and cfg.pad_hover_m == 0.01
    assert math.isclose(PadParams().grip_threshold_psi, cfg.grip_threshold_psi)


def test_no_assistance_within_the_radius_of_an_object_that_is_not_the_inferred_one() -> None:
    specs = by_name(SPECS)
    block, dice = specs["Wooden Block"], specs["Dice"]
    sim = Simulator(
        (block, dice),
        [Placement(block.name, 0.5, -0.05, 0.0), Placement(dice.name, 0.4, 0.25, 0.0)],
    )
    drive = Driver(sim)
    pad = sim.grasp_positions[1]
    tcp = sim.grasp_positions[0]
    drive.move("rigid", (tcp[0] + 0.5 - pad[0], tcp[1] - 0.05 - pad[1], block.height_m + 0.04))
    ctl = Controller(ControllerConfig())
    ctl.set_objects(sim.object_views())
    belief = np.full(ctl.belief.shape, 0.01)
    belief[ctl.object_names.index("Dice"), 1] = 1.0
    ctl.belief = belief / belief.sum()
    released = OperatorCommand(np.zeros(3), False)
    _, rec = ctl.tick(sim.state(), released)
    # Pad 1 is 4 cm above the block, but the robot believes in the dice: it keeps out.
    assert rec.assist_phase == "near" and rec.alpha == 1.0
    np.testing.assert_array_equal(rec.a, np.zeros(3))
    drive.move("rigid", (0.5, 0.0, 0.25))
    _, rec = ctl.tick(sim.state(), released)
    assert rec.assist_phase == "reach" and rec.alpha == 0.5 and np.linalg.norm(rec.a) > 0.01
