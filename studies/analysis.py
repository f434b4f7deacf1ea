"""Paired statistics of the within-subject study: the results JSON of CONTRACTS.md §5.

Each participant does one run in each condition. :func:`analyze` pairs the runs by participant,
compares the conditions with a paired t-test on every metric and reports the effect size d_z with
its exact 95 % confidence interval (by inverting the noncentral t distribution), plus a Wilcoxon
signed-rank test, a Shapiro-Wilk check of the differences and the sample size that would give 80 %
power at the observed effect. Every number in the output is finite or ``None`` (JSON null), so the
result always passes ``json.dumps(..., allow_nan=False)``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import optimize, stats

logger = logging.getLogger(__name__)

__all__ = [
    "BETTER",
    "METRIC_LABELS",
    "METRIC_NAMES",
    "RunSummary",
    "analyze",
    "ci95_dz",
    "n_for_power",
    "replications_table",
    "results_table",
    "summarize_replications",
]

METRIC_NAMES: tuple[str, ...] = ("success", "grasp_time_s", "grasp_distance_m", "input_time_s")
"""The metrics of the results JSON, in the paper's order."""

METRIC_LABELS: Mapping[str, str] = {
    "success": "Success rate",
    "grasp_time_s": "Grasp time (s)",
    "grasp_distance_m": "Grasp distance (m)",
    "input_time_s": "Input time (s)",
}
"""Human-readable name with unit of each metric, for tables and figure axes."""

BETTER: Mapping[str, int] = {
    "success": 1,
    "grasp_time_s": -1,
    "grasp_distance_m": -1,
    "input_time_s": -1,
}
"""Which way each metric improves: +1 when higher is better, −1 when lower is (less time, less
path, less operator effort; the paper reads all three that way)."""

_ALPHA = 0.05
_TARGET_POWER = 0.8
# Beyond this many participants the power search stops; the answer would be "not feasible" anyway.
_MAX_POWER_N = 10_000_000


@dataclass(frozen=True)
class RunSummary:
    """One finished run, reduced to what the analysis needs.

    Attributes:
        participant: Participant code, e.g. ``"P01"``.
        condition: ``"human"`` or ``"shared"``.
        success: Fraction of objects grasped successfully, in [0, 1].
        grasp_time_s: Time above the table per object, seconds.
        grasp_distance_m: End-effector path length above the table per object, metres.
        input_time_s: Time with non-zero operator input above the table per object, seconds.
        per_object: Object name → whether that object was grasped successfully.
    """

    participant: str
    condition: str
    success: float
    grasp_time_s: float
    grasp_distance_m: float
    input_time_s: float
    per_object: Mapping[str, bool]


def _finite_or_none(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _nct_cdf(x: float, df: int, nc: float) -> float:
    """Cdf of the noncentral t distribution at ``x``.

    scipy's ``nct.cdf`` returns NaN in patches of the far tail (e.g. x = 200, df = 1, nc = -45),
    where its survival function is still finite, so the survival function stands in there.
    """
    value = float(stats.nct.cdf(x, df, nc))
    if math.isfinite(value):
        return value
    return 1.0 - float(stats.nct.sf(x, df, nc))


def _expanding_root(func: Callable[[float], float], start: float, direction: float) -> float | None:
    """Root of a monotone ``func`` on the side of ``start`` where it lies, or ``None``.

    The bracket grows outwards from ``start`` in small doubling steps, so that it closes on the
    sign change long before it reaches the far tails, where scipy's noncentral t can return NaN.
    """
    f_start = func(start)
    if not math.isfinite(f_start):
        return None
    step = 0.25
    inner = start
    while step < 1e4:
        outer = start + direction * step
        f_outer = func(outer)
        if not math.isfinite(f_outer):
            return None
        if (f_outer > 0.0) != (f_start > 0.0):
            lo, hi = sorted((inner, outer))
            return float(optimize.brentq(func, lo, hi, xtol=1e-12, rtol=1e-12))
        inner = outer
        step *= 2.0
    return None


def ci95_dz(t_stat: float, n: int) -> tuple[float, float] | None:
    """Exact 95 % confidence interval of the paired effect size d_z.

    The observed t of a paired test with n pairs follows a noncentral t distribution with n − 1
    degrees of freedom and noncentrality δ = d_z·√n. The interval's ends are the δ for which the
    observed t sits at the 97.5th and the 2.5th percentile, divided by √n.

    Args:
        t_stat: Observed paired t statistic.
        n: Number of pairs, at least 2.

    Returns:
        ``(lower, upper)`` bounds of d_z, or ``None`` when t is not finite, n < 2 or the
        inversion fails numerically.
    """
    if n < 2 or not math.isfinite(t_stat):
        return None
    df = n - 1
    # The interval of -t is the mirror image of that of t; working with |t| keeps the search on
    # the side where scipy's noncentral t is most accurate.
    t_abs = abs(t_stat)
    bounds: list[float] = []
    for quantile, direction in ((0.975, -1.0), (0.025, 1.0)):
        # The cdf at the observed t falls as the noncentrality grows, so each end has one root;
        # at δ = |t| the cdf is near one half, so the .975 root lies below and the .025 one above.
        def excess(nc: float, quantile: float = quantile) -> float:
            return _nct_cdf(t_abs, df, nc) - quantile

        root = _expanding_root(excess, t_abs, direction)
        if root is None:
            logger.warning("could not invert the noncentral t for t=%g, n=%d", t_stat, n)
            return None
        bounds.append(root / math.sqrt(n))
    lower, upper = bounds
    return (lower, upper) if t_stat >= 0.0 else (-upper, -lower)


def _paired_power(dz: float, n: int) -> float:
    """Power of a two-sided paired t-test with n pairs at effect size dz."""
    df = n - 1
    t_crit = float(stats.t.ppf(1.0 - _ALPHA / 2.0, df))
    nc = abs(dz) * math.sqrt(n)
    return (1.0 - _nct_cdf(t_crit, df, nc)) + _nct_cdf(-t_crit, df, nc)


def n_for_power(dz: float | None, power: float = _TARGET_POWER) -> int | None:
    """Smallest number of pairs giving a two-sided paired t-test (α = .05) the wanted power.

    Args:
        dz: Assumed effect size d_z (its sign does not matter).
        power: Wanted power, in (α, 1).

    Returns:
        The number of pairs (at least 2), or ``None`` when dz is zero or undefined, or more than
        ten million pairs would be needed.
    """
    if dz is None or not math.isfinite(dz) or dz == 0.0:
        return None
    if _paired_power(dz, 2) >= power:
        return 2
    # Power grows with n at fixed dz, so double until it is reached and then bisect.
    lo, hi = 2, 4
    while _paired_power(dz, hi) < power:
        lo, hi = hi, hi * 2
        if hi > _MAX_POWER_N:
            return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if _paired_power(dz, mid) >= power:
            hi = mid
        else:
            lo = mid
    return hi


def _normalised_grasp(grasp: str) -> str:
    # The gripper has grasp frames "rigid", "soft_1" and "soft_2", but the protocol (and the
    # results JSON) speak only of an object's grasp type, rigid or soft.
    if grasp == "rigid":
        return "rigid"
    if grasp.startswith("soft"):
        return "soft"
    raise ValueError(f"an object's grasp must be 'rigid' or 'soft', got {grasp!r}")


def _mean_se(values: npt.NDArray[np.float64]) -> dict[str, float | None]:
    n = values.shape[0]
    mean = float(values.mean()) if n > 0 else None
    se = float(values.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    return {"mean": mean, "se": se}


def _metric_entry(
    *,
    baseline: str,
    baseline_values: npt.NDArray[np.float64],
    treatment: str,
    treatment_values: npt.NDArray[np.float64],
) -> dict[str, Any]:
    """The paired comparison of one metric; the two value arrays are aligned by participant."""
    n = baseline_values.shape[0]
    # The paper's sign convention: baseline − treatment (Human − Shared), so a positive t on
    # input time means Shared needed less input, as the paper's t(9) = 9.28.
    diff = baseline_values - treatment_values
    # Zero variance of the differences makes t, d_z and their interval undefined (0/0 or x/0),
    # so they are reported as null instead of letting scipy return NaN or inf.
    # Differences that agree to within rounding (every participant gained exactly one of 15
    # objects, say) count as constant too; otherwise rounding noise would give a t of 1e15.
    scale = float(np.abs(np.concatenate([baseline_values, treatment_values])).max(initial=0.0))
    constant_diff = n < 2 or float(np.ptp(diff)) <= 1e-12 * max(scale, 1e-300)
    sd_diff = 0.0 if constant_diff else float(diff.std(ddof=1))
    testable = not constant_diff and math.isfinite(sd_diff)

    t_stat: float | None = None
    p_value: float | None = None
    dz: float | None = None
    ci: tuple[float, float] | None = None
    if testable:
        test = stats.ttest_rel(baseline_values, treatment_values)
        t_stat = _finite_or_none(test.statistic)
        p_value = _finite_or_none(test.pvalue)
        dz = _finite_or_none(float(diff.mean()) / sd_diff)
        if t_stat is not None:
            ci = ci95_dz(t_stat, n)

    shapiro_p: float | None = None
    if n >= 3 and not constant_diff:
        shapiro_p = _finite_or_none(stats.shapiro(diff).pvalue)

    wilcoxon: dict[str, float | None] | None = None
    if n >= 1 and bool((diff != 0.0).any()):
        w = stats.wilcoxon(baseline_values, treatment_values)
        wilcoxon = {
            "statistic": _finite_or_none(w.statistic),
            "p": _finite_or_none(w.pvalue),
        }

    return {
        baseline: _mean_se(baseline_values),
        treatment: _mean_se(treatment_values),
        "t": t_stat,
        "df": max(n - 1, 0),
        "p": p_value,
        "dz": dz,
        "ci95": [ci[0], ci[1]] if ci is not None else None,
        "diff": f"{baseline} - {treatment}",
        "n": n,
        "shapiro_p": shapiro_p,
        "wilcoxon": wilcoxon,
        "n_for_80_power": n_for_power(dz),
    }


def analyze(
    runs: Sequence[RunSummary],
    *,
    objects: Sequence[Mapping[str, str]],
    conditions: Sequence[str] = ("human", "shared"),
) -> dict[str, Any]:
    """The study's results JSON (CONTRACTS.md §5) from its finished runs.

    Runs are paired by participant; a participant without a run in both conditions is left out
    (and logged), and ``participants`` counts the paired ones. Differences are taken as
    ``conditions[0] − conditions[1]`` ("human − shared", the paper's convention), so a positive t
    on grasp time means that shared control was faster.

    Args:
        runs: One summary per finished run.
        objects: The study's objects in protocol order, each ``{"name": ..., "grasp": ...}`` with
            grasp ``"rigid"`` or ``"soft"`` (grasp frame names ``"soft_1"``/``"soft_2"`` are read
            as ``"soft"``).
        conditions: The two conditions, the baseline first.

    Returns:
        The results as plain JSON-ready types, with ``None`` wherever a statistic is undefined.

    Raises:
        ValueError: When there are not exactly two conditions, a run has an unknown condition, a
            participant has two runs in one condition, or an object's grasp is unknown.
    """
    if len(conditions) != 2 or conditions[0] == conditions[1]:
        raise ValueError(f"a paired analysis needs two distinct conditions, got {conditions!r}")
    baseline, treatment = conditions[0], conditions[1]

    by_participant: dict[str, dict[str, RunSummary]] = {}
    for run in runs:
        if run.condition not in conditions:
            raise ValueError(
                f"run of {run.participant!r} has condition {run.condition!r}, "
                f"expected one of {list(conditions)}"
            )
        runs_of = by_participant.setdefault(run.participant, {})
        if run.condition in runs_of:
            raise ValueError(
                f"participant {run.participant!r} has more than one {run.condition!r} run"
            )
        runs_of[run.condition] = run

    paired = sorted(p for p, runs_of in by_participant.items() if len(runs_of) == 2)
    unpaired = sorted(set(by_participant) - set(paired))
    if unpaired:
        logger.info("left out participants without both conditions: %s", ", ".join(unpaired))

    object_list = [
        {"name": str(obj["name"]), "grasp": _normalised_grasp(str(obj["grasp"]))} for obj in objects
    ]
    object_names = [obj["name"] for obj in object_list]

    per_object_success: dict[str, dict[str, float | None]] = {}
    for condition in conditions:
        cond_runs = [by_participant[p][condition] for p in paired]
        table: dict[str, float | None] = {}
        for name in object_names:
            # An object a run never lifted has no trial of its own, yet it is a failure, as the
            # run's success (delivered ÷ objects) counts it: leaving it out would inflate the
            # per-object rates and make them disagree with the run-level success.
            outcomes = [bool(r.per_object.get(name, False)) for r in cond_runs]
            table[name] = float(np.mean(outcomes)) if outcomes else None
        per_object_success[condition] = table

    metrics: dict[str, dict[str, Any]] = {}
    for metric in METRIC_NAMES:
        base_values = np.array(
            [float(getattr(by_participant[p][baseline], metric)) for p in paired], dtype=np.float64
        )
        treat_values = np.array(
            [float(getattr(by_participant[p][treatment], metric)) for p in paired],
            dtype=np.float64,
        )
        if not (np.isfinite(base_values).all() and np.isfinite(treat_values).all()):
            raise ValueError(f"metric {metric!r} has a non-finite value in some run")
        metrics[metric] = _metric_entry(
            baseline=baseline,
            baseline_values=base_values,
            treatment=treatment,
            treatment_values=treat_values,
        )

    return {
        "participants": len(paired),
        "conditions": list(conditions),
        "objects": object_list,
        "per_object_success": per_object_success,
        "metrics": metrics,
    }


def _format_float(value: float | None, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _format_p(p: float | None) -> str:
    if p is None:
        return "–"
    return "<.001" if p < 0.001 else f"{p:.3f}"


def results_table(results: Mapping[str, Any]) -> str:
    """A plain-text report of the results JSON: the metric comparison and the per-object table.

    Args:
        results: The output of :func:`analyze`.

    Returns:
        Two tables separated by a blank line, with a trailing newline.
    """
    conditions: list[str] = list(results["conditions"])
    header = ["metric", *(f"{c} mean ± se" for c in conditions), "t(df)", "p", "dz [95% CI]"]
    rows: list[list[str]] = []
    for metric, entry in results["metrics"].items():
        cells = [METRIC_LABELS.get(metric, metric)]
        for condition in conditions:
            stat = entry[condition]
            cells.append(f"{_format_float(stat['mean'])} ± {_format_float(stat['se'])}")
        cells.append(f"{_format_float(entry['t'], 2)}({entry['df']})")
        cells.append(_format_p(entry["p"]))
        ci = entry["ci95"]
        ci_text = "" if ci is None else f" [{ci[0]:.2f}, {ci[1]:.2f}]"
        cells.append(f"{_format_float(entry['dz'], 2)}{ci_text}")
        rows.append(cells)

    object_header = ["object", "grasp", *conditions]
    object_rows: list[list[str]] = []
    for obj in results["objects"]:
        cells = [obj["name"], obj["grasp"]]
        for condition in conditions:
            cells.append(
                _format_float(results["per_object_success"][condition].get(obj["name"]), 2)
            )
        object_rows.append(cells)

    title = (
        f"Paired comparison, n = {results['participants']} participants "
        f"(t and d_z of {conditions[0]} - {conditions[1]})"
    )
    return (
        "\n".join(
            [
                title,
                _render(header, rows),
                "",
                "Per-object success rate",
                _render(object_header, object_rows),
            ]
        )
        + "\n"
    )


def _render(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(header, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    for row in rows:
        lines.append("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    return "\n".join(lines)


def _quantiles(values: Sequence[float | None], qs: Sequence[float]) -> list[float | None]:
    finite = np.array([v for v in values if v is not None], dtype=np.float64)
    if finite.size == 0:
        return [None for _ in qs]
    return [float(np.quantile(finite, q)) for q in qs]


def summarize_replications(studies: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The ``replications`` object of the results JSON from K analyses of independent studies.

    Per metric: each replication's p, d_z, t and mean difference (first − second arm, the sign of
    the single-study entries), and the power in each direction: the share of replications with
    p < .05 whose difference favours that arm (by :data:`BETTER`). A replication whose statistics
    are undefined (zero variance of the differences) counts as not significant. In an A/A study
    ``rejection_rate`` (either direction) is the false-positive rate.

    Args:
        studies: Outputs of :func:`analyze`, all with the same two conditions.

    Returns:
        ``{"k": K, "diff": "<first> - <second>", "metrics": {<metric>: {...}}}``.

    Raises:
        ValueError: When there is no study or their conditions differ.
    """
    if not studies:
        raise ValueError("need at least one replication")
    first, second = studies[0]["conditions"]
    if any(list(s["conditions"]) != [first, second] for s in studies):
        raise ValueError("every replication must compare the same two conditions")
    k = len(studies)
    metrics: dict[str, dict[str, Any]] = {}
    for metric in METRIC_NAMES:
        entries = [s["metrics"][metric] for s in studies]
        p_values: list[float | None] = [e["p"] for e in entries]
        mean_diff: list[float | None] = []
        for e in entries:
            a, b = e[first]["mean"], e[second]["mean"]
            mean_diff.append(None if a is None or b is None else float(a) - float(b))
        second_better = first_better = 0
        for p, d in zip(p_values, mean_diff, strict=True):
            if p is None or d is None or p >= _ALPHA or d == 0.0:
                continue
            # The difference is first − second: the second arm is better when it moves the
            # metric the good way, i.e. when the difference has the opposite sign to BETTER.
            if d * BETTER[metric] < 0.0:
                second_better += 1
            else:
                first_better += 1
        dz_values: list[float | None] = [e["dz"] for e in entries]
        finite_dz = [d for d in dz_values if d is not None]
        mean_dz = float(np.mean(finite_dz)) if finite_dz else None
        metrics[metric] = {
            "p": p_values,
            "dz": dz_values,
            "t": [e["t"] for e in entries],
            "mean_diff": mean_diff,
            f"power_{second}_better": second_better / k,
            f"power_{first}_better": first_better / k,
            "rejection_rate": (second_better + first_better) / k,
            "dz_mean": mean_dz,
            "dz_quantiles": dict(
                zip(
                    ("q025", "q50", "q975"), _quantiles(dz_values, (0.025, 0.5, 0.975)), strict=True
                )
            ),
            "mean_diff_quantiles": dict(
                zip(
                    ("q025", "q50", "q975"), _quantiles(mean_diff, (0.025, 0.5, 0.975)), strict=True
                )
            ),
            "n_for_80_power": n_for_power(mean_dz),
        }
    return {"k": k, "diff": f"{first} - {second}", "metrics": metrics}


def _range(quantiles: Mapping[str, float | None], digits: int) -> str:
    low = _format_float(quantiles["q025"], digits)
    high = _format_float(quantiles["q975"], digits)
    return f"[{low}, {high}]"


def replications_table(results: Mapping[str, Any]) -> str:
    """A plain-text report of the ``replications`` object: effect distributions and power.

    Args:
        results: A results JSON holding ``replications``.

    Returns:
        A titled table with a trailing newline.
    """
    reps = results["replications"]
    first, second = results["conditions"]
    header = [
        "metric",
        f"mean diff ({first} - {second}) median [95% range]",
        "d_z mean [95% range]",
        "median p",
        f"power {second} better",
        f"power {first} better",
        "n for 80 %",
    ]
    rows: list[list[str]] = []
    for metric in METRIC_NAMES:
        entry = reps["metrics"][metric]
        md = entry["mean_diff_quantiles"]
        dz = entry["dz_quantiles"]
        (median_p,) = _quantiles(entry["p"], (0.5,))
        n80 = entry["n_for_80_power"]
        rows.append(
            [
                METRIC_LABELS.get(metric, metric),
                f"{_format_float(md['q50'])} {_range(md, 3)}",
                f"{_format_float(entry['dz_mean'], 2)} {_range(dz, 2)}",
                _format_p(median_p),
                f"{entry[f'power_{second}_better']:.2f}",
                f"{entry[f'power_{first}_better']:.2f}",
                "–" if n80 is None else str(n80),
            ]
        )
    title = (
        f"{reps['k']} replications of n = {results['participants']} participants; "
        f"differences and d_z are {first} - {second}.\nPower: the share of replications with "
        "p < .05 favouring that arm (success: higher is better; times, distance, input: lower)."
    )
    return "\n".join([title, _render(header, rows)]) + "\n"
