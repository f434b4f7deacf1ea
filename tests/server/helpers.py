"""Builders of database rows for the server tests."""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field

import numpy as np
from sqlalchemy.orm import Session

from server.models import Participant, Run, Study, Trial
from server.sample_writer import SampleRow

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


def sample_row(run_id: int, tick: int, **overrides: object) -> SampleRow:
    """A plausible sample; distinct values per tick so that order and values can be checked."""
    values: dict[str, object] = {
        "run_id": run_id,
        "tick": tick,
        "t_s": tick * 0.01,
        "ee_m": [0.3 + tick * 1e-4, -0.1, 0.2 + tick / 3.0],
        "force_n": 1.5 + tick,
        "pressure_psi": 2.25,
        "gripper_width_m": 0.04,
        "alpha": 0.5,
        "input_active": tick % 2 == 0,
        "over_table": tick % 3 != 0,
        "loop_dt_s": 0.01,
        "trial_index": None if tick % 5 == 4 else tick // 100,
        "q_rad": np.linspace(-1.0, 1.0, 7) + tick,
        "a_h": [0.1, 0.0, -0.1],
        "a_r": [0.0, 0.2, 0.0],
        "a": [0.05, 0.1, -0.05],
        "belief": np.full((2, 3), 1.0 / 6.0),
        "axes": [0.0, 0.5, -0.5, 1.0],
        "buttons": np.zeros(17),
    }
    values.update(overrides)
    return SampleRow.from_arrays(**values)  # type: ignore[arg-type]
