"""Study protocols as data: which objects, which grasp each needs, the conditions, α and β."""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from riso_control.catalog import ObjectSpec, load_catalog
from riso_control.controller import ControllerConfig, Mode

PROTOCOLS = ("riso-2023",)


class ProtocolError(ValueError):
    """A protocol file is malformed; the message names the field."""


@dataclass(frozen=True)
class ProtocolObject:
    name: str
    grasp: str


@dataclass(frozen=True)
class Protocol:
    name: str
    title: str
    task: str
    participants: int
    conditions: tuple[str, ...]
    counterbalance: str
    practice_s: float
    trial_timeout_s: float
    control_rate_hz: float
    layout: str
    alpha: float
    beta: float
    arbitration: str
    assist_mode: str
    objects: tuple[ProtocolObject, ...]

    def controller_config(self, condition: str) -> ControllerConfig:
        """The controller settings for one condition of this protocol."""
        if condition not in self.conditions:
            raise ProtocolError(f"condition must be one of {self.conditions}, got {condition!r}")
        mode: Mode = "human" if condition == "human" else "shared"
        return ControllerConfig(
            mode=mode,
            alpha=1.0 if mode == "human" else self.alpha,
            beta=self.beta,
            arbitration="confidence" if self.arbitration == "confidence" else "fixed",
            assist_mode="argmax" if self.assist_mode == "argmax" else "mean",
            dt_s=1.0 / self.control_rate_hz,
        )

    def condition_order(self, roster_position: int) -> tuple[str, ...]:
        """Counterbalanced order for the participant at this roster position (0-based).

        Alternating: even positions start with Shared, odd with Human, so any roster has half
        (rounded up) starting with Shared.
        """
        if roster_position < 0:
            raise ValueError("roster position must be ≥ 0")
        order = ("shared", "human") if roster_position % 2 == 0 else ("human", "shared")
        return tuple(c for c in order if c in self.conditions)

    def catalog(self) -> tuple[ObjectSpec, ...]:
        """The catalog entries of this protocol's objects, in protocol order."""
        specs = {s.name: s for s in load_catalog()}
        missing = [o.name for o in self.objects if o.name not in specs]
        if missing:
            raise ProtocolError(f"objects not in the catalog: {missing}")
        return tuple(specs[o.name] for o in self.objects)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        d["objects"] = [asdict(o) for o in self.objects]
        return d


def _field(data: dict[str, Any], key: str, kind: type, where: str = "") -> Any:
    if key not in data:
        raise ProtocolError(f"protocol: missing field {where}{key!r}")
    value = data[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind):
        raise ProtocolError(f"protocol: field {where}{key!r} must be {kind.__name__}")
    return value


def parse_protocol(data: dict[str, Any]) -> Protocol:
    shared = data.get("shared", {})
    if not isinstance(shared, dict):
        raise ProtocolError("protocol: [shared] must be a table")
    objects_raw = data.get("object")
    if not isinstance(objects_raw, list) or not objects_raw:
        raise ProtocolError("protocol: needs at least one [[object]]")
    objects: list[ProtocolObject] = []
    for i, o in enumerate(objects_raw):
        name = _field(o, "name", str, f"object[{i}].")
        grasp = _field(o, "grasp", str, f"object[{i}].")
        if grasp not in ("rigid", "soft"):
            raise ProtocolError(f"protocol: object[{i}].grasp must be 'rigid' or 'soft'")
        objects.append(ProtocolObject(name, grasp))
    conditions = tuple(_field(data, "conditions", list))
    if not conditions or any(c not in ("human", "shared") for c in conditions):
        raise ProtocolError("protocol: conditions must be a list of 'human' and/or 'shared'")
    alpha = _field(shared, "alpha", float, "shared.")
    beta = _field(shared, "beta", float, "shared.")
    if not 0.0 <= alpha <= 1.0:
        raise ProtocolError("protocol: shared.alpha must be in [0, 1]")
    if beta < 0.0:
        raise ProtocolError("protocol: shared.beta must be ≥ 0")
    rate = _field(data, "control_rate_hz", float)
    if not 1.0 <= rate <= 2000.0:
        raise ProtocolError("protocol: control_rate_hz must be in [1, 2000]")
    return Protocol(
        name=_field(data, "name", str),
        title=str(data.get("title", "")),
        task=str(data.get("task", "")),
        participants=int(data.get("participants", 10)),
        conditions=conditions,
        counterbalance=str(data.get("counterbalance", "alternate")),
        practice_s=float(data.get("practice_s", 0.0)),
        trial_timeout_s=_field(data, "trial_timeout_s", float),
        control_rate_hz=rate,
        layout=str(data.get("layout", "random")),
        alpha=alpha,
        beta=beta,
        arbitration=str(shared.get("arbitration", "fixed")),
        assist_mode=str(shared.get("assist_mode", "mean")),
        objects=tuple(objects),
    )


def load_protocol(name_or_path: str | Path = "riso-2023") -> Protocol:
    """Load a shipped protocol by name (``"riso-2023"``) or any protocol file by path."""
    if isinstance(name_or_path, Path) or str(name_or_path).endswith(".toml"):
        text = Path(name_or_path).read_text("utf-8")
    elif name_or_path in PROTOCOLS:
        folder = str(name_or_path).replace("-", "_")
        text = resources.files("studies").joinpath(f"{folder}/protocol.toml").read_text("utf-8")
    else:
        raise ProtocolError(f"unknown protocol {name_or_path!r}; known: {PROTOCOLS}")
    try:
        return parse_protocol(tomllib.loads(text))
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"protocol is not valid TOML: {exc}") from exc


def object_names(protocol: Protocol) -> Sequence[str]:
    return [o.name for o in protocol.objects]
