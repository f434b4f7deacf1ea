"""Publication figures of the study results (the output of :func:`studies.analysis.analyze`).

Figures are built as :class:`matplotlib.figure.Figure` objects, never through pyplot, so that no
window, backend or list of open figures is involved. The house style is applied through
``matplotlib.rc_context``, which does set matplotlib's process-wide parameters for its duration,
so drawing and saving hold one lock: a web server can call these functions from many threads.
Colours are from the Okabe-Ito palette, which stays distinct under the common colour-vision
deficiencies, and the conditions also differ by hatching so that they survive greyscale print.
"""

from __future__ import annotations

import io
import logging
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Literal

import matplotlib as mpl
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from studies.analysis import METRIC_LABELS, METRIC_NAMES

logger = logging.getLogger(__name__)

__all__ = [
    "figure_svg",
    "metrics_figure",
    "per_object_figure",
    "significance_label",
    "write_figures",
]

FigureKind = Literal["metrics", "per_object"]

# Okabe-Ito orange and blue; further conditions, if any, take the palette's next colours.
_CONDITION_COLOURS: tuple[str, ...] = ("#E69F00", "#0072B2", "#009E73", "#CC79A7")
_CONDITION_HATCHES: tuple[str, ...] = ("", "//", "..", "xx")


# Fixed metadata keeps repeated exports byte-identical, which keeps figure diffs honest.
_METADATA: Mapping[str, Mapping[str, Any]] = {
    "svg": {"Date": None},
    "pdf": {"CreationDate": None, "ModDate": None},
    "png": {},
}

_PNG_DPI = 300

# Serialises the stretches of code that run under the style's rc_context (see the module docstring).
_STYLE_LOCK = threading.RLock()


@contextmanager
def _style() -> Iterator[None]:
    # The house style, written out as a literal so that the type checker knows every key.
    with (
        _STYLE_LOCK,
        mpl.rc_context(
            {
                "font.size": 9.0,
                "axes.titlesize": 10.0,
                "axes.labelsize": 9.0,
                "xtick.labelsize": 8.5,
                "ytick.labelsize": 8.5,
                "legend.fontsize": 8.5,
                "axes.spines.top": False,
                "axes.spines.right": False,
                "hatch.linewidth": 0.6,
                # Keep text as text in SVG and embed TrueType in PDF, so that labels stay
                # searchable and editable in the paper's figures.
                "svg.fonttype": "none",
                "pdf.fonttype": 42,
                # SVG element ids are hashes salted at random unless a salt is set: with a
                # fixed one, the same figure gives the same file.
                "svg.hashsalt": "riso",
            }
        ),
    ):
        yield


def significance_label(p: float | None) -> str:
    """Stars for a p value: ``***`` < .001, ``**`` < .01, ``*`` < .05, else ``n.s.``.

    Args:
        p: Two-sided p value, or ``None`` when the test was undefined.

    Returns:
        The label; ``"n/a"`` when there is no p value.
    """
    if p is None:
        return "n/a"
    if p < 0.001:
        return "***"
    if p < 0.01:
        return "**"
    if p < 0.05:
        return "*"
    return "n.s."


def _condition_style(index: int) -> tuple[str, str]:
    return (
        _CONDITION_COLOURS[index % len(_CONDITION_COLOURS)],
        _CONDITION_HATCHES[index % len(_CONDITION_HATCHES)],
    )


def _metric_panel(
    ax: Axes, metric: str, entry: Mapping[str, Any], conditions: Sequence[str]
) -> None:
    means = [entry[c]["mean"] for c in conditions]
    ses = [entry[c]["se"] for c in conditions]
    positions = list(range(len(conditions)))
    for index, (position, mean, se) in enumerate(zip(positions, means, ses, strict=True)):
        colour, hatch = _condition_style(index)
        ax.bar(
            position,
            0.0 if mean is None else mean,
            width=0.62,
            color=colour,
            hatch=hatch,
            edgecolor="black",
            linewidth=0.6,
        )
        if mean is not None and se is not None:
            ax.errorbar(position, mean, yerr=se, color="black", capsize=4, linewidth=1.0)
    ax.set_xticks(positions, [c.capitalize() for c in conditions])
    ax.set_xlim(-0.6, len(conditions) - 0.4)
    ax.set_title(METRIC_LABELS.get(metric, metric).split(" (")[0])
    ax.set_ylabel(METRIC_LABELS.get(metric, metric))

    tops = [(m or 0.0) + (s or 0.0) for m, s in zip(means, ses, strict=True)]
    top = max([*tops, 0.0])
    if metric == "success":
        # A success rate lives on [0, 1]; leave head room above 1 for the significance bracket.
        ax.set_ylabel("Success rate (fraction)")
        ax.set_ylim(0.0, 1.18)
        ax.set_yticks([0.0, 0.25, 0.5, 0.75, 1.0])
        bracket_y = max(top, 1.0) * 1.04
    else:
        head = top if top > 0.0 else 1.0
        ax.set_ylim(0.0, head * 1.25)
        bracket_y = head * 1.06
    if len(conditions) == 2:
        # A bracket over the two bars carries the paired test's result.
        tick = bracket_y * 0.02
        ax.plot(
            [0, 0, 1, 1],
            [bracket_y - tick, bracket_y, bracket_y, bracket_y - tick],
            color="black",
            linewidth=0.8,
        )
        ax.text(
            0.5,
            bracket_y,
            significance_label(entry.get("p")),
            ha="center",
            va="bottom",
            fontsize=9.5,
        )


def metrics_figure(results: Mapping[str, Any]) -> Figure:
    """Four bar panels, one per metric, comparing the conditions (mean ± SE).

    Each panel carries the paired t-test's significance: ``*`` p < .05, ``**`` p < .01,
    ``***`` p < .001, ``n.s.`` otherwise.

    Args:
        results: The results JSON (CONTRACTS.md §5).

    Returns:
        The figure, 7.2 × 2.6 inches (a two-column paper width).
    """
    conditions = list(results["conditions"])
    metrics: Mapping[str, Any] = results["metrics"]
    names = [m for m in METRIC_NAMES if m in metrics] + [
        m for m in metrics if m not in METRIC_NAMES
    ]
    with _style():
        fig = Figure(figsize=(7.2, 2.6), layout="constrained")
        axes = fig.subplots(1, max(len(names), 1), squeeze=False)[0]
        for ax, metric in zip(axes, names, strict=False):
            _metric_panel(ax, metric, metrics[metric], conditions)
        fig.suptitle(f"n = {results['participants']} participants (mean ± SE)", fontsize=9.0)
    return fig


def per_object_figure(results: Mapping[str, Any]) -> Figure:
    """Success rate per object and condition (the paper's Table I as grouped bars).

    Objects run down the vertical axis in protocol order, so that long names need no rotation,
    and each name is tagged with its grasp type.

    Args:
        results: The results JSON (CONTRACTS.md §5).

    Returns:
        The figure; its height grows with the number of objects.
    """
    conditions = list(results["conditions"])
    objects: Sequence[Mapping[str, str]] = results["objects"]
    per_object: Mapping[str, Mapping[str, float | None]] = results["per_object_success"]
    n_objects = len(objects)
    bar_height = 0.8 / max(len(conditions), 1)
    with _style():
        fig = Figure(figsize=(4.8, 1.0 + 0.32 * max(n_objects, 1)), layout="constrained")
        ax = fig.subplots()
        # Row 0 is at the top, as in a table.
        rows = [n_objects - 1 - i for i in range(n_objects)]
        for index, condition in enumerate(conditions):
            colour, hatch = _condition_style(index)
            offset = (index - (len(conditions) - 1) / 2.0) * bar_height
            values = [per_object[condition].get(obj["name"]) for obj in objects]
            ax.barh(
                [row - offset for row in rows],
                [0.0 if v is None else v for v in values],
                height=bar_height,
                color=colour,
                hatch=hatch,
                edgecolor="black",
                linewidth=0.5,
                label=condition.capitalize(),
            )
        ax.set_yticks(rows, [f"{obj['name']} ({obj['grasp']})" for obj in objects])
        # A little room past 1 so that a perfect score's bar edge is not hidden by the frame.
        ax.set_xlim(0.0, 1.02)
        ax.set_xticks([0.0, 0.25, 0.5, 0.75, 1.0])
        ax.set_xlabel("Success rate (fraction of participants)")
        ax.set_ylim(-0.6, n_objects - 0.4)
        ax.grid(axis="x", linewidth=0.4, alpha=0.5)
        ax.set_axisbelow(True)
        ax.legend(
            loc="upper center",
            bbox_to_anchor=(0.5, 1.0),
            ncols=len(conditions),
            frameon=False,
            borderaxespad=-1.6,
        )
        ax.set_title(f"Per-object success, n = {results['participants']}", pad=18.0)
    return fig


def _figure(results: Mapping[str, Any], kind: FigureKind) -> Figure:
    if kind == "metrics":
        return metrics_figure(results)
    if kind == "per_object":
        return per_object_figure(results)
    raise ValueError(f"unknown figure kind {kind!r}; expected 'metrics' or 'per_object'")


def _save(fig: Figure, target: Path | IO[Any], fmt: str) -> None:
    with _style():
        fig.savefig(
            target,
            format=fmt,
            dpi=_PNG_DPI if fmt == "png" else "figure",
            metadata=dict(_METADATA.get(fmt, {})),
        )


def figure_svg(results: Mapping[str, Any], kind: FigureKind) -> str:
    """One figure as SVG text, e.g. for a web page.

    Args:
        results: The results JSON (CONTRACTS.md §5).
        kind: ``"metrics"`` or ``"per_object"``.

    Returns:
        The SVG document; its text stays as ``<text>`` elements.

    Raises:
        ValueError: When ``kind`` is unknown.
    """
    buffer = io.StringIO()
    _save(_figure(results, kind), buffer, "svg")
    return buffer.getvalue()


def write_figures(
    results: Mapping[str, Any],
    out_dir: str | Path,
    formats: Sequence[str] = ("svg", "png", "pdf"),
) -> list[Path]:
    """Writes both figures in every format as ``<out_dir>/<kind>.<format>``.

    Args:
        results: The results JSON (CONTRACTS.md §5).
        out_dir: Directory to write into; created if missing.
        formats: File formats, any that matplotlib writes (``svg``, ``png``, ``pdf``, ...).

    Returns:
        The written paths, figure by figure, in the order of ``formats``.

    Raises:
        ValueError: When a format is not one matplotlib can write.
    """
    directory = Path(out_dir)
    kinds: tuple[FigureKind, ...] = ("metrics", "per_object")
    supported = Figure().canvas.get_supported_filetypes()
    unknown = [fmt for fmt in formats if fmt not in supported]
    if unknown:
        raise ValueError(
            f"unsupported figure formats {unknown}; matplotlib writes {sorted(supported)}"
        )
    directory.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for kind in kinds:
        fig = _figure(results, kind)
        for fmt in formats:
            path = directory / f"{kind}.{fmt}"
            _save(fig, path, fmt)
            written.append(path)
            logger.info("wrote %s", path)
    return written
