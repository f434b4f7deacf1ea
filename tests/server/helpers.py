"""Builders of database rows for the server tests."""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from riso_control.controller import TickRecord
from riso_control.input_mapping import N_BUTTONS, GamepadSnapshot
from server.db.models import Participant, Run, Study, Trial
from server.db.sample_writer import SampleRow

PROTOCOL_SPEC = {
    "conditions": ["human", "shared"],
    "objects": [{"name": "Chocolate Syrup", "grasp": "rigid"}, {"name": "Egg", "grasp": "soft"}],
    "alpha": 0.5,
    "beta": 20.0,
}


@dataclass
class StudyTree:
    study: Study
    participants: list[Participant] = field(default_factory=list)
    runs: list[Run] = field(default_factory=list)


def add_study_tree(
    session: Session, *, name: str = "pilot", codes: tuple[str, ...] = ("P01",)
) -> StudyTree:
    """A study with one participant per code and one `human` run each; flushed."""
    study = Study(name=name, protocol="riso-2023", protocol_spec=PROTOCOL_SPEC)
    tree = StudyTree(study)
    for position, code in enumerate(codes):
        participant = Participant(
            study=study, code=code, condition_order=["human", "shared"], position=position
        )
        run = Run(
            participant=participant,
            condition="human",
            seed=1234 + position,
            layout=[{"object": "Egg", "xyz_m": [0.5, 0.1, 0.02]}],
            operator_token_hash=secrets.token_hex(32),
            n_objects=2,
        )
        tree.participants.append(participant)
        tree.runs.append(run)
    session.add(study)
    session.flush()
    return tree


def add_trial(session: Session, run: Run, index: int, **overrides: object) -> Trial:
    values: dict[str, object] = {
        "run": run,
        "index": index,
        "object": "Egg",
        "grasp": "soft",
        "started_t_s": 1.0 * index,
    }
    values.update(overrides)
    trial = Trial(**values)
    session.add(trial)
    session.flush()
    return trial


_RECORD_FIELDS = frozenset(f.name for f in fields(TickRecord))


def sample_row(run_id: int, tick: int, **overrides: object) -> SampleRow:
    """A plausible sample written from a tick record, as the recorder writes one; distinct values
    per tick so that order and values can be checked.

    ``overrides`` replace fields of the record (``force_n=-1.0``) or of the row's context
    (``trial_index``, ``loop_dt_s``, ``t_s``, ``snapshot``, ``started_unix_s``).
    """
    record_values: dict[str, Any] = {
        "ee_m": np.array([0.3 + tick * 1e-4, -0.1, 0.2 + tick / 3.0]),
        "force_n": 1.5 + tick,
        "pressure_psi": 2.25,
        # Distinct per tick, finer than the export's 0.01 psi (so the rounding shows), and never
        # a tie at 0.005 psi (where numpy's and Python's rounding differ).
        "pressure_setpoint_psi": -4.0 - tick / 77.0,
        "gripper_width_m": 0.04,
        "alpha": 0.5,
        "input_active": tick % 2 == 0,
        "over_table": tick % 3 != 0,
        "q_rad": np.linspace(-1.0, 1.0, 7) + tick,
        "a_h": np.array([0.1, 0.0, -0.1]),
        "a_r": np.array([0.0, 0.2, 0.0]),
        "a": np.array([0.05, 0.1, -0.05]),
        "belief": np.full((2, 3), 1.0 / 6.0),
    }
    context: dict[str, Any] = {
        "t_s": tick * 0.01,
        "loop_dt_s": 0.01,
        "trial_index": None if tick % 5 == 4 else tick // 100,
        "snapshot": GamepadSnapshot((0.0, 0.5, -0.5, 1.0), (0.0,) * N_BUTTONS),
    }
    for name, value in overrides.items():
        if name in _RECORD_FIELDS:
            record_values[name] = value
        elif name in context or name == "started_unix_s":
            context[name] = value
        else:
            raise TypeError(f"sample_row() has no field {name!r}")
    record = replace(TickRecord.empty(), **record_values)
    return SampleRow.from_tick(record, run_id=run_id, tick=tick, **context)
