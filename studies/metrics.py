"""The user study's per-run metrics (the paper's grasp time, grasp distance and input time).

Every metric is taken only over the parts of a run when the arm is above the table, so time spent
carrying an object to the bin and back does not count. Samples are joined into intervals with one
convention throughout: the interval from sample ``i`` to sample ``i + 1`` (duration
``t[i+1] - t[i]``, path length ``‖ee[i+1] - ee[i]‖``) counts when sample ``i`` is over the table,
and it counts as input time when sample ``i`` also has non-zero operator input. The last sample
of a run therefore opens no interval.

Two ways in compute the same numbers: :func:`run_metrics` on whole arrays (analysis, exports) and
:class:`MetricsAccumulator` one sample at a time in O(1) memory (the server's control loop).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

__all__ = [
    "MetricsAccumulator",
    "RunMetricValues",
    "SegmentMetricValues",
    "run_metrics",
    "segment_metrics",
]


@dataclass(frozen=True)
class SegmentMetricValues:
    """Totals over one stretch of samples (a trial or a whole run), not divided by anything.

    Attributes:
        duration_s: Time above the table, seconds.
        distance_m: End-effector path length above the table, metres.
        input_time_s: Time above the table with non-zero operator input, seconds.
    """

    duration_s: float
    distance_m: float
    input_time_s: float


@dataclass(frozen=True)
class RunMetricValues:
    """The paper's four metrics for one run.

    Attributes:
        success: Fraction of objects grasped successfully, in [0, 1].
        grasp_time_s: Time above the table per object, seconds.
        grasp_distance_m: End-effector path length above the table per object, metres.
        input_time_s: Time above the table with non-zero operator input per object, seconds.
    """

    success: float
    grasp_time_s: float
    grasp_distance_m: float
    input_time_s: float


def _validated_arrays(
    t_s: npt.ArrayLike,
    ee_m: npt.ArrayLike,
    input_active: npt.ArrayLike,
    over_table: npt.ArrayLike,
) -> tuple[
    npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_], npt.NDArray[np.bool_]
]:
    """Converts and checks the per-sample arrays; see :func:`segment_metrics` for the shapes."""
    t = np.asarray(t_s, dtype=np.float64)
    ee = np.asarray(ee_m, dtype=np.float64)
    active = np.asarray(input_active)
    over = np.asarray(over_table)
    if t.ndim != 1:
        raise ValueError(f"t_s must have shape (T,), got {t.shape}")
    n_samples = t.shape[0]
    if ee.shape != (n_samples, 3):
        raise ValueError(f"ee_m must have shape ({n_samples}, 3) to match t_s, got {ee.shape}")
    for name, flags in (("input_active", active), ("over_table", over)):
        if flags.shape != (n_samples,):
            raise ValueError(
                f"{name} must have shape ({n_samples},) to match t_s, got {flags.shape}"
            )
        # Only genuine booleans (or 0/1, as the CSV export writes them) are accepted, so that a
        # column of joystick magnitudes passed by mistake is caught rather than truthiness-cast.
        if flags.dtype != np.bool_ and not np.isin(flags, (0, 1)).all():
            raise ValueError(f"{name} must be boolean (or 0/1)")
    if not np.isfinite(t).all():
        raise ValueError("t_s must be finite")
    if not np.isfinite(ee).all():
        raise ValueError("ee_m must be finite")
    if n_samples > 1 and bool((np.diff(t) < 0.0).any()):
        first_bad = int(np.argmax(np.diff(t) < 0.0))
        raise ValueError(
            f"t_s must be non-decreasing; t_s[{first_bad + 1}] = {t[first_bad + 1]} s "
            f"comes before t_s[{first_bad}] = {t[first_bad]} s"
        )
    return t, ee, active.astype(np.bool_), over.astype(np.bool_)


def _check_counts(n_objects: int, n_success: int) -> None:
    if n_objects < 1:
        raise ValueError(f"n_objects must be at least 1, got {n_objects}")
    if not 0 <= n_success <= n_objects:
        raise ValueError(f"n_success must be in [0, n_objects={n_objects}], got {n_success}")


def segment_metrics(
    *,
    t_s: npt.ArrayLike,
    ee_m: npt.ArrayLike,
    input_active: npt.ArrayLike,
    over_table: npt.ArrayLike,
) -> SegmentMetricValues:
    """Totals above the table over a stretch of samples, e.g. one trial.

    To make per-trial totals add up to the run's totals, give each trial its samples from its
    first sample up to and including the first sample of the next trial (``[a, b + 1)``), so that
    the interval joining two trials is counted once, in the trial it starts in.

    Args:
        t_s: Sample times, seconds, shape (T,), non-decreasing.
        ee_m: End-effector positions, metres, shape (T, 3), base frame.
        input_active: Whether the operator's input was non-zero at each sample, shape (T,).
        over_table: Whether the arm was above the table at each sample, shape (T,).

    Returns:
        The time, path length and input time above the table. Fewer than two samples give zeros.

    Raises:
        ValueError: When the shapes disagree, a value is not finite, or time goes backwards.
    """
    t, ee, active, over = _validated_arrays(t_s, ee_m, input_active, over_table)
    if t.shape[0] < 2:
        return SegmentMetricValues(duration_s=0.0, distance_m=0.0, input_time_s=0.0)
    dt_s = np.diff(t)
    step_m = np.linalg.norm(np.diff(ee, axis=0), axis=1)
    counts = over[:-1]
    counts_input = counts & active[:-1]
    duration_s = float(dt_s[counts].sum())
    # Input time is a subset of the same intervals, but numpy's pairwise summation rounds a
    # subset differently from the whole: the clamp removes that last-bit excess only.
    input_time_s = min(float(dt_s[counts_input].sum()), duration_s)
    return SegmentMetricValues(
        duration_s=duration_s,
        distance_m=float(step_m[counts].sum()),
        input_time_s=input_time_s,
    )


def run_metrics(
    *,
    t_s: npt.ArrayLike,
    ee_m: npt.ArrayLike,
    input_active: npt.ArrayLike,
    over_table: npt.ArrayLike,
    n_objects: int,
    n_success: int,
) -> RunMetricValues:
    """The paper's metrics for one run.

    Args:
        t_s: Sample times, seconds, shape (T,), non-decreasing.
        ee_m: End-effector positions, metres, shape (T, 3), base frame.
        input_active: Whether the operator's input was non-zero at each sample, shape (T,).
        over_table: Whether the arm was above the table at each sample, shape (T,).
        n_objects: Number of objects in the run (the divisor of the three totals), at least 1.
        n_success: Number of objects grasped successfully, in [0, n_objects].

    Returns:
        Success fraction, and grasp time (s), grasp distance (m) and input time (s) per object.

    Raises:
        ValueError: When the arrays are malformed (see :func:`segment_metrics`) or the counts are
            out of range.
    """
    _check_counts(n_objects, n_success)
    totals = segment_metrics(t_s=t_s, ee_m=ee_m, input_active=input_active, over_table=over_table)
    return _per_object(totals, n_objects=n_objects, n_success=n_success)


def _per_object(totals: SegmentMetricValues, *, n_objects: int, n_success: int) -> RunMetricValues:
    return RunMetricValues(
        success=n_success / n_objects,
        grasp_time_s=totals.duration_s / n_objects,
        grasp_distance_m=totals.distance_m / n_objects,
        input_time_s=totals.input_time_s / n_objects,
    )


class MetricsAccumulator:
    """Computes :func:`run_metrics` one sample at a time, in O(1) memory.

    Feed every sample of a run, in time order, to :meth:`add`; :meth:`result` can be read at any
    point (a live dashboard) and gives the same numbers as :func:`run_metrics` on the samples added
    so far, up to floating-point summation order.
    """

    def __init__(self) -> None:
        self._duration_s = 0.0
        self._distance_m = 0.0
        self._input_time_s = 0.0
        self._n_samples = 0
        # The previous sample opens the interval that the next sample closes.
        self._last_t_s = 0.0
        self._last_ee_m = np.zeros(3, dtype=np.float64)
        self._last_counts = False
        self._last_counts_input = False

    @property
    def n_samples(self) -> int:
        """Number of samples added so far."""
        return self._n_samples

    def add(
        self,
        t_s: float,
        ee_m: npt.ArrayLike,
        input_active: bool,
        over_table: bool,
    ) -> None:
        """Adds one sample.

        Args:
            t_s: Sample time, seconds; not earlier than the previous sample's.
            ee_m: End-effector position, metres, shape (3,), base frame.
            input_active: Whether the operator's input is non-zero at this sample.
            over_table: Whether the arm is above the table at this sample.

        Raises:
            ValueError: When the position is not shape (3,), a value is not finite, or time goes
                backwards. The accumulator is unchanged in that case.
        """
        t = float(t_s)
        ee = np.asarray(ee_m, dtype=np.float64)
        if ee.shape != (3,):
            raise ValueError(f"ee_m must have shape (3,), got {ee.shape}")
        if not math.isfinite(t) or not np.isfinite(ee).all():
            raise ValueError("t_s and ee_m must be finite")
        if self._n_samples > 0:
            if t < self._last_t_s:
                raise ValueError(f"t_s must be non-decreasing; got {t} s after {self._last_t_s} s")
            if self._last_counts:
                dt_s = t - self._last_t_s
                self._duration_s += dt_s
                dx, dy, dz = (ee - self._last_ee_m).tolist()
                self._distance_m += math.sqrt(dx * dx + dy * dy + dz * dz)
                if self._last_counts_input:
                    self._input_time_s += dt_s
        self._last_t_s = t
        self._last_ee_m = ee.copy()
        self._last_counts = bool(over_table)
        self._last_counts_input = bool(over_table) and bool(input_active)
        self._n_samples += 1

    def totals(self) -> SegmentMetricValues:
        """The undivided totals so far (as :func:`segment_metrics` gives them)."""
        return SegmentMetricValues(
            duration_s=self._duration_s,
            distance_m=self._distance_m,
            input_time_s=self._input_time_s,
        )

    def result(self, n_objects: int, n_success: int) -> RunMetricValues:
        """The run's metrics from the samples added so far.

        Args:
            n_objects: Number of objects in the run, at least 1.
            n_success: Number of objects grasped successfully, in [0, n_objects].

        Returns:
            The same values as :func:`run_metrics` on the same samples.

        Raises:
            ValueError: When the counts are out of range.
        """
        _check_counts(n_objects, n_success)
        return _per_object(self.totals(), n_objects=n_objects, n_success=n_success)
