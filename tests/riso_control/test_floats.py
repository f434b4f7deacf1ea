"""The per-tick float helpers: the same float64 bits as numpy's constructor; and the trial
segmenter's inference, which it reuses while the record's belief is the same array."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from riso_control._floats import frozen3, joints7
from riso_control.controller import GRASP_NAMES, TickRecord
from riso_control.trials import TrialSegmenter

any_float = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)


@settings(max_examples=300, deadline=None)
@given(st.lists(any_float, min_size=7, max_size=7))
def test_the_helpers_give_numpys_arrays_bit_for_bit(values: list[float]) -> None:
    joints = joints7(values)
    expected = np.array(values)
    assert joints.tobytes() == expected.tobytes()
    assert joints.dtype == np.float64 and joints.shape == (7,)
    assert joints.flags.c_contiguous and joints.flags.aligned and joints.flags.writeable
    joints[0] = 1.0  # a copy of its own: writing it changes nothing else
    assert joints7(values).tobytes() == expected.tobytes()

    x, y, z = values[:3]
    frozen = frozen3(x, y, z)
    assert frozen.tobytes() == np.array((x, y, z)).tobytes()
    assert frozen.dtype == np.float64 and frozen.shape == (3,) and frozen.flags.aligned
    assert not frozen.flags.writeable


def _record(t_s: float, belief: np.ndarray, objects: tuple[str, ...]) -> TickRecord:
    return dataclasses.replace(
        TickRecord.empty(), t_s=t_s, belief=belief, objects=objects, input_active=True
    )


def test_the_segmenter_reads_each_new_belief_and_reuses_an_unchanged_one() -> None:
    names = ("Dice", "Washer")
    g = len(GRASP_NAMES)
    first = np.full((2, g), 0.1)
    first[1, 2] = 0.5
    segmenter = TrialSegmenter()
    segmenter.update(_record(0.00, first, names), [])
    assert segmenter.current is not None
    assert segmenter.current.inferred == ("Washer", GRASP_NAMES[2])
    # A new belief array (the controller never writes into the old one) is read again.
    second = np.full((2, g), 0.1)
    second[0, 1] = 0.5
    segmenter.update(_record(0.01, second, names), [])
    assert segmenter.current.inferred == ("Dice", GRASP_NAMES[1])
    # The same array with other object names (a new set of hypotheses) is read again too.
    segmenter.update(_record(0.02, second, ("Beans", "Washer")), [])
    assert segmenter.current.inferred == ("Beans", GRASP_NAMES[1])
    segmenter.update(_record(0.03, second, ("Beans", "Washer")), [])
    assert segmenter.current.inferred == ("Beans", GRASP_NAMES[1])
