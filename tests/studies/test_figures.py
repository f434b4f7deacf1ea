"""Figures of the results: written in every format, labelled, and not blank."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest

from studies.analysis import RunSummary, analyze
from studies.figures import figure_svg, metrics_figure, significance_label, write_figures

OBJECTS = [
    {"name": "Chocolate Syrup", "grasp": "rigid"},
    {"name": "Large Marker Extra Long Name", "grasp": "soft"},
    {"name": "Sponge", "grasp": "soft"},
]


@pytest.fixture
def results() -> dict[str, Any]:
    rng = np.random.default_rng(11)
    runs = []
    for i in range(10):
        for condition, speedup in (("human", 1.0), ("shared", 0.7)):
            outcomes = {
                o["name"]: bool(rng.random() < 0.5 + 0.3 * (condition == "shared")) for o in OBJECTS
            }
            runs.append(
                RunSummary(
                    participant=f"P{i:02d}",
                    condition=condition,
                    success=sum(outcomes.values()) / len(OBJECTS),
                    grasp_time_s=20.0 * speedup + rng.normal(0.0, 1.0),
                    grasp_distance_m=1.0 * speedup + rng.normal(0.0, 0.05),
                    input_time_s=12.0 * speedup**2 + rng.normal(0.0, 1.0),
                    per_object=outcomes,
                )
            )
    return analyze(runs, objects=OBJECTS)


def test_figures_are_written_in_all_three_formats(results: dict[str, Any], tmp_path: Path) -> None:
    paths = write_figures(results, tmp_path / "figures")
    names = sorted(p.name for p in paths)
    assert names == sorted(
        f"{kind}.{fmt}" for kind in ("metrics", "per_object") for fmt in ("svg", "png", "pdf")
    )
    for path in paths:
        assert path.is_file()
        assert path.stat().st_size > 1000, path
    assert (tmp_path / "figures" / "metrics.pdf").read_bytes().startswith(b"%PDF")
    assert (tmp_path / "figures" / "metrics.png").read_bytes().startswith(b"\x89PNG")


def test_the_same_results_give_the_same_files(results: dict[str, Any], tmp_path: Path) -> None:
    """Byte for byte, in every format, so that a figure's diff in the repository means a change
    in what it shows."""
    first = write_figures(results, tmp_path / "a")
    second = write_figures(results, tmp_path / "b")
    for a, b in zip(first, second, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_metrics_svg_carries_the_metric_labels_and_stars(results: dict[str, Any]) -> None:
    svg = figure_svg(results, "metrics")
    assert svg.lstrip().startswith("<?xml")
    for label in ("Grasp time (s)", "Grasp distance (m)", "Input time (s)", "Success rate"):
        assert label in svg
    # Grasp distance differs by 30 % with little noise, so it is highly significant.
    assert results["metrics"]["grasp_distance_m"]["p"] < 0.001
    assert "***" in svg


def test_per_object_svg_names_every_object(results: dict[str, Any]) -> None:
    svg = figure_svg(results, "per_object")
    for obj in OBJECTS:
        assert obj["name"] in svg
    assert "Human" in svg and "Shared" in svg


def test_png_is_not_blank(results: dict[str, Any], tmp_path: Path) -> None:
    paths = write_figures(results, tmp_path, formats=("png",))
    for path in paths:
        pixels = matplotlib.image.imread(path)
        assert pixels.ndim == 3
        assert float(pixels[..., :3].var()) > 1e-3, f"{path.name} looks blank"


def test_figures_survive_undefined_statistics(tmp_path: Path) -> None:
    runs = [
        RunSummary("P1", c, 1.0, 10.0, 1.0, 5.0, {o["name"]: True for o in OBJECTS})
        for c in ("human", "shared")
    ]
    results = analyze(runs, objects=OBJECTS)
    buffer = io.BytesIO()
    metrics_figure(results).savefig(buffer, format="png")
    assert buffer.getvalue().startswith(b"\x89PNG")
    assert "n/a" in figure_svg(results, "metrics")


def test_unknown_figure_kind_and_format_are_errors(results: dict[str, Any], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown figure kind"):
        figure_svg(results, "violin")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unsupported figure formats"):
        write_figures(results, tmp_path, formats=("docx",))


@pytest.mark.parametrize(
    ("p", "label"),
    [(0.0004, "***"), (0.004, "**"), (0.04, "*"), (0.05, "n.s."), (0.6, "n.s."), (None, "n/a")],
)
def test_significance_stars(p: float | None, label: str) -> None:
    assert significance_label(p) == label
