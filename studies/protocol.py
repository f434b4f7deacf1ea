"""Study protocols as data: which objects, which grasp each needs, the conditions, α and β, and
how the Shared condition's robot behaves (its variant, α gating, the grasp phase's force law)."""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from riso_control.catalog import ObjectSpec, load_catalog
from riso_control.controller import SHARED_VARIANTS, ControllerConfig, Mode
from studies.participants import Population, load_population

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
    #: The simulated operators' population file, relative to the protocol's folder ("" = none).
    operator_model: str = ""
    #: The folder the protocol was loaded from, to resolve ``operator_model``.
    folder: str = ""

    def operator_model_path(self) -> Path | None:
        """Where this protocol's operator-model file is (None when it names none)."""
        if not self.operator_model:
            return None
        return Path(self.folder) / self.operator_model

    def population(self) -> Population:
        """The simulated participants' population (the committed fit, or our defaults).

        Raises:
            ValueError: the named operator-model file is malformed.
        """
        path = self.operator_model_path()
        return load_population(path) if path is not None else Population()

    #: The Shared condition's variant: "paper" (the default) or "conservative".
    shared_variant: str = "paper"
    alpha_gating: bool = False
    alpha_gate_margin: float = 0.2
    #: The grasp phase ([shared.grasp]); see ``ControllerConfig`` for each one's meaning.
    grasp_phase_radius_m: float = 0.05
    align_gain_per_s: float = 4.0
    contact_force_setpoint_n: float = 15.0
    contact_force_gain_mps_per_n: float = 0.002
    contact_force_max_speed_mps: float = 0.03

    def controller_config(self, condition: str) -> ControllerConfig:
        """The controller settings for one condition of this protocol.

        Both conditions use the protocol's Shared variant, so that everything but the robot's
        share (α = 1 in Human mode) is the same between them.
        """
        if condition not in self.conditions:
            raise ProtocolError(f"condition must be one of {self.conditions}, got {condition!r}")
        mode: Mode = "human" if condition == "human" else "shared"
        return ControllerConfig.preset(
            self.shared_variant,
            mode=mode,
            alpha=1.0 if mode == "human" else self.alpha,
            beta=self.beta,
            arbitration="confidence" if self.arbitration == "confidence" else "fixed",
            assist_mode="argmax" if self.assist_mode == "argmax" else "mean",
            dt_s=1.0 / self.control_rate_hz,
            alpha_gating=self.alpha_gating,
            alpha_gate_margin=self.alpha_gate_margin,
            grasp_phase_radius_m=self.grasp_phase_radius_m,
            align_gain_per_s=self.align_gain_per_s,
            contact_force_setpoint_n=self.contact_force_setpoint_n,
            contact_force_gain_mps_per_n=self.contact_force_gain_mps_per_n,
            contact_force_max_speed_mps=self.contact_force_max_speed_mps,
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


#: [shared.grasp] fields and their defaults (the ``Protocol`` fields of the same names).
_GRASP_FIELDS: tuple[str, ...] = (
    "grasp_phase_radius_m",
    "align_gain_per_s",
    "contact_force_setpoint_n",
    "contact_force_gain_mps_per_n",
    "contact_force_max_speed_mps",
)


def _optional(table: dict[str, Any], key: str, kind: type, default: Any, where: str) -> Any:
    if key not in table:
        return default
    return _field(table, key, kind, where)


def parse_protocol(data: dict[str, Any], folder: str = "") -> Protocol:
    shared = data.get("shared", {})
    if not isinstance(shared, dict):
        raise ProtocolError("protocol: [shared] must be a table")
    grasp = shared.get("grasp", {})
    if not isinstance(grasp, dict):
        raise ProtocolError("protocol: [shared.grasp] must be a table")
    unknown = sorted(set(grasp) - set(_GRASP_FIELDS))
    if unknown:
        raise ProtocolError(f"protocol: unknown field(s) in [shared.grasp]: {unknown}")
    variant = _optional(shared, "variant", str, "paper", "shared.")
    if variant not in SHARED_VARIANTS:
        raise ProtocolError(
            f"protocol: shared.variant must be one of {sorted(SHARED_VARIANTS)}, got {variant!r}"
        )
    defaults = Protocol.__dataclass_fields__
    grasp_values = {
        key: _optional(grasp, key, float, defaults[key].default, "shared.grasp.")
        for key in _GRASP_FIELDS
    }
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
    protocol = Protocol(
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
        operator_model=str(data.get("operator_model", "")),
        folder=folder,
        shared_variant=variant,
        alpha_gating=_optional(shared, "alpha_gating", bool, False, "shared."),
        alpha_gate_margin=_optional(shared, "alpha_gate_margin", float, 0.2, "shared."),
        **grasp_values,
    )
    # Every value must make a valid controller: say which field when one does not.
    for condition in protocol.conditions:
        try:
            protocol.controller_config(condition)
        except ValueError as exc:
            raise ProtocolError(f"protocol: [shared] {exc}") from exc
    return protocol


def protocol_source(name_or_path: str | Path = "riso-2023") -> tuple[Path | None, str]:
    """Where a protocol is read from and its text: a shipped one by name or any file by path.

    Returns:
        ``(path, text)``; ``path`` is the file on disk (``None`` when the package is installed
        in a form that has no files, such as a zip).
    """
    if isinstance(name_or_path, Path) or str(name_or_path).endswith(".toml"):
        path = Path(name_or_path)
        return path, path.read_text("utf-8")
    if name_or_path in PROTOCOLS:
        folder = str(name_or_path).replace("-", "_")
        resource = resources.files("studies").joinpath(f"{folder}/protocol.toml")
        on_disk = Path(str(resource))
        return (on_disk if on_disk.is_file() else None), resource.read_text("utf-8")
    raise ProtocolError(f"unknown protocol {name_or_path!r}; known: {PROTOCOLS}")


def load_protocol(name_or_path: str | Path = "riso-2023") -> Protocol:
    """Load a shipped protocol by name (``"riso-2023"``) or any protocol file by path."""
    path, text = protocol_source(name_or_path)
    # The folder that the protocol's relative file names (its operator model) are read from.
    if path is not None:
        folder = str(path.resolve().parent)
    else:
        sub = str(name_or_path).replace("-", "_")
        folder = str(Path(str(resources.files("studies").joinpath(sub))))
    try:
        return parse_protocol(tomllib.loads(text), folder)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"protocol is not valid TOML: {exc}") from exc


def object_names(protocol: Protocol) -> Sequence[str]:
    return [o.name for o in protocol.objects]
