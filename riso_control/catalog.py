"""The object catalog: what each study item is, physically, from a TOML file a lab can extend."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

Shape = Literal["box", "cylinder", "ring", "pile"]
GraspKind = Literal["rigid", "soft"]
SURFACES = ("smooth_plastic", "textured_plastic", "metal", "wood", "food_coated", "granular")


class CatalogError(ValueError):
    """A catalog entry is missing a field or has a value out of range; the message names it."""


@dataclass(frozen=True)
class ObjectSpec:
    """One catalog item. Lengths in metres, mass in kilograms.

    For a pile, ``mass_kg`` is the whole heap and ``item_*`` describe one piece.
    """

    name: str
    grasp: GraspKind
    shape: Shape
    height_m: float
    mass_kg: float
    surface: str
    top_flat_fraction: float
    source: str
    size_x_m: float = 0.0
    size_y_m: float = 0.0
    diameter_m: float = 0.0
    inner_diameter_m: float = 0.0
    item_count: int = 1
    item_diameter_m: float = 0.0
    item_mass_kg: float = 0.0

    @property
    def is_pile(self) -> bool:
        return self.shape == "pile"

    @property
    def footprint_radius_m(self) -> float:
        """Radius of the smallest disk around the footprint (for layout spacing)."""
        if self.shape == "box":
            return 0.5 * math.hypot(self.size_x_m, self.size_y_m)
        return 0.5 * self.diameter_m

    @property
    def footprint_area_m2(self) -> float:
        if self.shape == "box":
            return self.size_x_m * self.size_y_m
        outer = math.pi * (0.5 * self.diameter_m) ** 2
        if self.shape == "ring":
            return outer - math.pi * (0.5 * self.inner_diameter_m) ** 2
        return outer

    def extent_along_m(self, axis_angle_rad: float, yaw_rad: float) -> float:
        """Width of the footprint measured along a horizontal axis (e.g. the fingers' axis)."""
        if self.shape == "box":
            rel = axis_angle_rad - yaw_rad
            return abs(self.size_x_m * math.cos(rel)) + abs(self.size_y_m * math.sin(rel))
        return self.diameter_m


def _require(entry: Mapping[str, Any], key: str, index: int, kind: type) -> Any:
    name = entry.get("name", f"#{index}")
    if key not in entry:
        raise CatalogError(f"object {name!r}: missing field {key!r}")
    value = entry[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise CatalogError(f"object {name!r}: field {key!r} must be {kind.__name__}")
    return value


def _positive(name: str, key: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise CatalogError(f"object {name!r}: field {key!r} must be > 0, got {value}")
    return value


def parse_catalog(data: Mapping[str, Any]) -> tuple[ObjectSpec, ...]:
    """Validate a parsed catalog (``{"object": [...]}``) into specs, naming any bad field."""
    entries = data.get("object")
    if not isinstance(entries, list) or not entries:
        raise CatalogError("catalog needs at least one [[object]] table")
    specs: list[ObjectSpec] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        name = _require(entry, "name", i, str)
        if name in seen:
            raise CatalogError(f"object {name!r} appears twice")
        seen.add(name)
        grasp = _require(entry, "grasp", i, str)
        if grasp not in ("rigid", "soft"):
            raise CatalogError(f"object {name!r}: field 'grasp' must be 'rigid' or 'soft'")
        shape = _require(entry, "shape", i, str)
        if shape not in ("box", "cylinder", "ring", "pile"):
            raise CatalogError(
                f"object {name!r}: field 'shape' must be box, cylinder, ring or pile"
            )
        surface = _require(entry, "surface", i, str)
        if surface not in SURFACES:
            raise CatalogError(f"object {name!r}: field 'surface' must be one of {SURFACES}")
        fields: dict[str, Any] = {
            "name": name,
            "grasp": grasp,
            "shape": shape,
            "surface": surface,
            "height_m": _positive(name, "height_m", _require(entry, "height_m", i, float)),
            "source": _require(entry, "source", i, str),
            "top_flat_fraction": float(entry.get("top_flat_fraction", 1.0)),
        }
        if not 0.0 < fields["top_flat_fraction"] <= 1.0:
            raise CatalogError(f"object {name!r}: field 'top_flat_fraction' must be in (0, 1]")
        if shape == "box":
            for key in ("size_x_m", "size_y_m"):
                fields[key] = _positive(name, key, _require(entry, key, i, float))
        else:
            fields["diameter_m"] = _positive(
                name, "diameter_m", _require(entry, "diameter_m", i, float)
            )
        if shape == "ring":
            inner = _positive(
                name, "inner_diameter_m", _require(entry, "inner_diameter_m", i, float)
            )
            if inner >= fields["diameter_m"]:
                raise CatalogError(f"object {name!r}: 'inner_diameter_m' must be < 'diameter_m'")
            fields["inner_diameter_m"] = inner
        if shape == "pile":
            count = _require(entry, "item_count", i, int)
            if count < 1:
                raise CatalogError(f"object {name!r}: field 'item_count' must be ≥ 1")
            fields["item_count"] = count
            fields["item_diameter_m"] = _positive(
                name, "item_diameter_m", _require(entry, "item_diameter_m", i, float)
            )
            fields["item_mass_kg"] = _positive(
                name, "item_mass_kg", _require(entry, "item_mass_kg", i, float)
            )
            fields["mass_kg"] = count * fields["item_mass_kg"]
        else:
            fields["mass_kg"] = _positive(name, "mass_kg", _require(entry, "mass_kg", i, float))
        specs.append(ObjectSpec(**fields))
    return tuple(specs)


def load_catalog(path: Path | None = None) -> tuple[ObjectSpec, ...]:
    """Load a catalog file; without a path, the study's own 15 objects shipped with the package."""
    if path is None:
        text = resources.files("riso_control").joinpath("data/objects.toml").read_text("utf-8")
    else:
        text = Path(path).read_text("utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CatalogError(f"catalog is not valid TOML: {exc}") from exc
    return parse_catalog(data)


def by_name(specs: Sequence[ObjectSpec]) -> dict[str, ObjectSpec]:
    return {s.name: s for s in specs}
