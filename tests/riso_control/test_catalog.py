"""The object catalog a lab edits, and the seeded table layouts the study draws from it."""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from riso_control.catalog import CatalogError, load_catalog, parse_catalog
from riso_control.scene import Box2, SceneGeometry, random_layout

STUDY_OBJECTS = {
    "Chocolate Syrup", "Lego Tower", "Glue Bottle", "Beans", "Dice", "Fidget Spinner",
    "Lego Block", "Metal Nuts", "M&M's", "Plastic Nuts", "Toy Propeller", "Toy Wheel (big)",
    "Toy Wheel (small)", "Washer", "Wooden Block",
}  # fmt: skip


def _shipped_data() -> dict[str, Any]:
    text = resources.files("riso_control").joinpath("data/objects.toml").read_text("utf-8")
    return tomllib.loads(text)


def test_shipped_catalog_is_the_studys_fifteen_objects() -> None:
    specs = load_catalog()
    assert len(specs) == 15
    assert {s.name for s in specs} == STUDY_OBJECTS
    assert {s.name for s in specs if s.grasp == "rigid"} == {
        "Chocolate Syrup",
        "Lego Tower",
        "Glue Bottle",
    }
    for s in specs:
        assert s.source.strip(), f"{s.name} has no source"
        assert s.mass_kg > 0.0 and s.height_m > 0.0


def test_rigid_items_fit_between_the_fingers() -> None:
    """Every rigid-grasp item is narrower than the Franka Hand's 80 mm stroke one way round."""
    for s in load_catalog():
        if s.grasp == "rigid":
            widths = [s.extent_along_m(0.0, 0.0), s.extent_along_m(math.pi / 2, 0.0)]
            assert min(widths) < 0.08, s.name


def test_piles_weigh_their_pieces() -> None:
    for s in load_catalog():
        if s.is_pile:
            assert s.mass_kg == pytest.approx(s.item_count * s.item_mass_kg)


def test_load_catalog_reads_a_labs_own_file(tmp_path: Path) -> None:
    path = tmp_path / "objects.toml"
    path.write_text(
        '[[object]]\nname = "Cup"\ngrasp = "rigid"\nshape = "cylinder"\ndiameter_m = 0.07\n'
        'height_m = 0.09\nmass_kg = 0.2\nsurface = "smooth_plastic"\nsource = "measured"\n',
        "utf-8",
    )
    (cup,) = load_catalog(path)
    assert (cup.name, cup.diameter_m, cup.top_flat_fraction) == ("Cup", 0.07, 1.0)


def test_invalid_toml_is_a_catalog_error(tmp_path: Path) -> None:
    path = tmp_path / "objects.toml"
    path.write_text("[[object]\nname = ", "utf-8")
    with pytest.raises(CatalogError, match="TOML"):
        load_catalog(path)


REQUIRED = {
    "Washer": ["name", "grasp", "shape", "surface", "height_m", "source", "diameter_m",
               "inner_diameter_m", "mass_kg"],
    "Lego Tower": ["size_x_m", "size_y_m", "mass_kg"],
    "Beans": ["item_count", "item_diameter_m", "item_mass_kg", "diameter_m"],
}  # fmt: skip


@pytest.mark.parametrize(
    "obj, field", [(o, f) for o, fields in REQUIRED.items() for f in fields]
)  # fmt: skip
def test_missing_field_is_named(obj: str, field: str) -> None:
    data = copy.deepcopy(_shipped_data())
    entry = next(e for e in data["object"] if e["name"] == obj)
    del entry[field]
    with pytest.raises(CatalogError, match=f"'{field}'"):
        parse_catalog(data)


@pytest.mark.parametrize(
    "obj, field, value",
    [
        ("Washer", "diameter_m", -0.03),
        ("Washer", "height_m", 0.0),
        ("Washer", "mass_kg", -0.011),
        ("Lego Tower", "size_x_m", -0.032),
        ("Lego Tower", "size_y_m", float("nan")),
        ("Beans", "item_mass_kg", -1.0),
        ("Beans", "item_count", 0),
        ("Washer", "inner_diameter_m", 0.04),
        ("Dice", "top_flat_fraction", 1.5),
        ("Dice", "mass_kg", "heavy"),
        ("Dice", "height_m", True),
        ("Dice", "surface", "velvet"),
        ("Dice", "grasp", "magnetic"),
        ("Dice", "shape", "sphere"),
    ],
)
def test_bad_value_is_named(obj: str, field: str, value: object) -> None:
    data = copy.deepcopy(_shipped_data())
    entry = next(e for e in data["object"] if e["name"] == obj)
    entry[field] = value
    with pytest.raises(CatalogError, match=f"'{field}'"):
        parse_catalog(data)


def test_duplicate_and_empty_catalogs_are_rejected() -> None:
    data = _shipped_data()
    with pytest.raises(CatalogError, match="twice"):
        parse_catalog({"object": [data["object"][0], data["object"][0]]})
    with pytest.raises(CatalogError):
        parse_catalog({"object": []})
    with pytest.raises(CatalogError):
        parse_catalog({})


def test_random_layout_is_deterministic_for_a_seed() -> None:
    specs = load_catalog()
    assert random_layout(specs, 7) == random_layout(specs, 7)
    assert random_layout(specs, 7) != random_layout(specs, 8)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_random_layout_places_everything_apart_on_the_table(seed: int) -> None:
    specs = load_catalog()
    area = SceneGeometry().placement
    layout = random_layout(specs, seed)
    assert sorted(p.name for p in layout) == sorted(s.name for s in specs)
    radius = {s.name: s.footprint_radius_m for s in specs}
    for p in layout:
        r = radius[p.name]
        assert area.x_min <= p.x_m - r and p.x_m + r <= area.x_max, p
        assert area.y_min <= p.y_m - r and p.y_m + r <= area.y_max, p
        assert -math.pi / 2 <= p.yaw_rad <= math.pi / 2
    for i, a in enumerate(layout):
        for b in layout[i + 1 :]:
            gap = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) - radius[a.name] - radius[b.name]
            assert gap >= 0.025 - 1e-12, (a.name, b.name)


def test_random_layout_says_when_the_table_is_too_crowded() -> None:
    crowded = SceneGeometry(placement=Box2(0.4, 0.6, -0.1, 0.1))  # each fits, not all at once
    with pytest.raises(ValueError, match="crowded"):
        random_layout(load_catalog(), 0, crowded)


def test_random_layout_names_the_problem_when_an_object_cannot_fit() -> None:
    small = SceneGeometry(placement=Box2(0.4, 0.5, 0.0, 0.1))  # the propeller alone is 10 cm
    with pytest.raises(ValueError, match="crowded"):
        random_layout(load_catalog(), 0, small)
