"""Intent inference and assistance (the paper's Eq. 5-8): properties that hold for any scene."""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from riso_control import intent

FloatArray = npt.NDArray[np.float64]
FAST = settings(max_examples=80, deadline=None)

coords = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
betas = st.floats(0.0, 1e5, allow_nan=False, allow_infinity=False)


@st.composite
def scenes(
    draw: st.DrawFn, max_objects: int = 8, max_grasps: int = 3
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(belief, targets, grasp_pos, next_grasp_pos) with random sizes, in a 2 m cube."""
    n = draw(st.integers(1, max_objects))
    g = draw(st.integers(1, max_grasps))
    weights = draw(hnp.arrays(np.float64, (n, g), elements=st.floats(1e-3, 1.0)))
    targets = draw(hnp.arrays(np.float64, (n, g, 3), elements=coords))
    now = draw(hnp.arrays(np.float64, (g, 3), elements=coords))
    step = draw(hnp.arrays(np.float64, (3,), elements=st.floats(-0.05, 0.05)))
    return weights / weights.sum(), targets, now, now + step


@FAST
@given(scenes(), betas)
def test_posterior_is_a_finite_distribution_for_any_beta(
    scene: tuple[FloatArray, ...], beta: float
) -> None:
    belief, targets, now, nxt = scene
    post = intent.update_belief(belief, targets, now, nxt, beta)
    assert post.shape == belief.shape
    assert np.all(np.isfinite(post))
    assert np.all(post >= 0.0)
    assert post.sum() == pytest.approx(1.0, abs=1e-12)


@FAST
@given(scenes(), betas)
def test_zero_action_leaves_the_belief_unchanged(
    scene: tuple[FloatArray, ...], beta: float
) -> None:
    belief, targets, now, _ = scene
    post = intent.update_belief(belief, targets, now, now.copy(), beta)
    np.testing.assert_allclose(post, belief, rtol=1e-12, atol=1e-15)


@FAST
@given(scenes())
def test_beta_zero_means_actions_carry_no_information(scene: tuple[FloatArray, ...]) -> None:
    belief, targets, now, nxt = scene
    post = intent.update_belief(belief, targets, now, nxt, 0.0)
    np.testing.assert_allclose(post, belief, rtol=1e-12, atol=1e-15)


@FAST
@given(scenes(), st.floats(0.0, 300.0))
def test_posterior_is_bayes_rule_with_the_boltzmann_likelihood(
    scene: tuple[FloatArray, ...], beta: float
) -> None:
    """The compiled update against Eq. 5-7 written out: b' ∝ b · exp(β (‖o−s‖² − ‖o−s'‖²))."""
    belief, targets, now, nxt = scene
    closer = np.sum((targets - now) ** 2, axis=-1) - np.sum((targets - nxt) ** 2, axis=-1)
    expected = belief * np.exp(beta * closer)
    expected /= expected.sum()
    post = intent.update_belief(belief, targets, now, nxt, beta)
    np.testing.assert_allclose(post, expected, rtol=1e-9, atol=1e-300)


def test_the_hot_path_refuses_nothing_silently() -> None:
    """A NaN belief or a step that no hypothesis survives gives NaN (which the controller
    refuses and keeps its belief), never a made-up distribution."""
    targets = np.zeros((2, 1, 3))
    now = np.zeros((1, 3))
    nxt = np.full((1, 3), 0.01)
    nan_belief = np.array([[np.nan], [1.0]])
    assert np.isnan(intent.posterior_unchecked(nan_belief, targets, now, nxt, 100.0)).all()
    no_mass = np.zeros((2, 1))
    assert np.isnan(intent.posterior_unchecked(no_mass, targets, now, nxt, 100.0)).all()


@st.composite
def approach_scenes(draw: st.DrawFn) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int]:
    """One grasp frame moving straight at target k; every other target lies less far along that
    direction than target k, so no other hypothesis is approached as fast."""
    n = draw(st.integers(2, 10))
    k = draw(st.integers(0, n - 1))
    now = draw(hnp.arrays(np.float64, (1, 3), elements=st.floats(-0.5, 0.5)))
    direction = draw(hnp.arrays(np.float64, (3,), elements=st.floats(-1.0, 1.0)))
    assume(np.linalg.norm(direction) > 0.1)
    u = direction / np.linalg.norm(direction)
    dist = draw(st.floats(0.1, 0.6))
    targets = np.empty((n, 1, 3))
    for o in range(n):
        if o == k:
            targets[o, 0] = now[0] + dist * u
            continue
        w = draw(hnp.arrays(np.float64, (3,), elements=st.floats(-0.6, 0.6)))
        perpendicular = w - (w @ u) * u
        along = draw(st.floats(-0.6, 0.5 * dist))
        targets[o, 0] = now[0] + perpendicular + along * u
    weights = draw(hnp.arrays(np.float64, (n, 1), elements=st.floats(0.05, 1.0)))
    step = draw(st.floats(0.002, 0.02))
    return weights / weights.sum(), targets, now, now + step * u, k


@FAST
@given(approach_scenes(), st.floats(1.0, 1e4))
def test_moving_straight_at_a_target_raises_its_probability(
    scene: tuple[FloatArray, FloatArray, FloatArray, FloatArray, int], beta: float
) -> None:
    belief, targets, now, nxt, k = scene
    post = intent.update_belief(belief, targets, now, nxt, beta)
    assert post[k, 0] > belief[k, 0]
    # It also becomes relatively more likely than every other hypothesis.
    others = np.arange(len(belief)) != k
    assert np.all(post[k, 0] / post[others, 0] > belief[k, 0] / belief[others, 0])


@FAST
@given(scenes(), betas, st.data())
def test_zero_prior_hypotheses_stay_zero(
    scene: tuple[FloatArray, ...], beta: float, data: st.DataObject
) -> None:
    belief, targets, now, nxt = scene
    assume(belief.size >= 2)
    mask = data.draw(hnp.arrays(np.bool_, belief.shape))
    assume(mask.any() and not mask.all())
    prior = np.where(mask, 0.0, belief)
    post = intent.update_belief(prior, targets, now, nxt, beta)
    assert np.all(post[mask] == 0.0)
    assert post.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.all(np.isfinite(post))


def _valid() -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    belief = np.full((4, 3), 1.0 / 12)
    targets = np.zeros((4, 3, 3))
    now = np.zeros((3, 3))
    return belief, targets, now, now + 0.01


@pytest.mark.parametrize(
    "which, bad",
    [
        ("belief", np.full(12, 1.0 / 12)),
        ("belief", np.full((4, 2), 1.0 / 8)),
        ("targets", np.zeros((4, 3, 2))),
        ("targets", np.zeros((3, 3, 3))),
        ("now", np.zeros((2, 3))),
        ("next", np.zeros((3, 2))),
    ],
)
def test_bad_shapes_raise_value_error(which: str, bad: FloatArray) -> None:
    args = dict(zip(("belief", "targets", "now", "next"), _valid(), strict=True))
    args[which] = bad
    with pytest.raises(ValueError):
        intent.update_belief(args["belief"], args["targets"], args["now"], args["next"], 1.0)


@pytest.mark.parametrize("beta", [-1e-9, -1.0, float("nan"), float("inf")])
def test_negative_or_non_finite_beta_raises(beta: float) -> None:
    with pytest.raises(ValueError):
        intent.update_belief(*_valid(), beta)


@pytest.mark.parametrize(
    "belief",
    [np.zeros((4, 3)), np.full((4, 3), -0.1), np.full((4, 3), np.nan)],
    ids=["no-mass", "negative", "nan"],
)
def test_invalid_belief_raises(belief: FloatArray) -> None:
    _, targets, now, nxt = _valid()
    with pytest.raises(ValueError):
        intent.update_belief(belief, targets, now, nxt, 1.0)


def _assist_loop(belief: FloatArray, targets: FloatArray, grasp_pos: FloatArray) -> list[float]:
    out = [0.0, 0.0, 0.0]
    for o in range(belief.shape[0]):
        for g in range(belief.shape[1]):
            for k in range(3):
                out[k] += float(belief[o, g]) * (float(targets[o, g, k]) - float(grasp_pos[g, k]))
    return out


@FAST
@given(scenes(max_objects=20))
def test_assist_action_is_the_belief_weighted_sum_of_displacements(
    scene: tuple[FloatArray, ...],
) -> None:
    belief, targets, now, _ = scene
    a_r = intent.assist_action(belief, targets, now)
    assert a_r.shape == (3,)
    np.testing.assert_allclose(a_r, _assist_loop(belief, targets, now), rtol=1e-9, atol=1e-12)


@FAST
@given(scenes(max_objects=20))
def test_argmax_assistance_points_to_the_most_likely_target(
    scene: tuple[FloatArray, ...],
) -> None:
    belief, targets, now, _ = scene
    o, g = np.unravel_index(int(np.argmax(belief)), belief.shape)
    a_r = intent.assist_action(belief, targets, now, mode="argmax")
    np.testing.assert_allclose(now[g] + a_r, targets[o, g], atol=1e-12)


def test_certain_belief_assists_straight_to_its_target() -> None:
    targets = np.array([[[0.5, 0.1, 0.02]], [[0.4, -0.2, 0.05]]])
    now = np.array([[0.3, 0.0, 0.3]])
    a_r = intent.assist_action(np.array([[0.0], [1.0]]), targets, now)
    np.testing.assert_allclose(a_r, [0.1, -0.2, -0.25], atol=1e-15)


def test_assist_action_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError):
        intent.assist_action(np.full((2, 3), 1 / 6), np.zeros((2, 2, 3)), np.zeros((3, 3)))


vectors = hnp.arrays(np.float64, (3,), elements=st.floats(-10.0, 10.0))


@FAST
@given(vectors, vectors, st.floats(0.0, 1.0))
def test_blend_is_alpha_weighted(a_h: FloatArray, a_r: FloatArray, alpha: float) -> None:
    np.testing.assert_allclose(
        intent.blend(a_h, a_r, alpha), alpha * a_h + (1.0 - alpha) * a_r, rtol=1e-12, atol=1e-12
    )


def test_blend_ends_are_pure_operator_and_pure_robot() -> None:
    a_h, a_r = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.2, -0.1])
    np.testing.assert_array_equal(intent.blend(a_h, a_r, 1.0), a_h)
    np.testing.assert_array_equal(intent.blend(a_h, a_r, 0.0), a_r)


@pytest.mark.parametrize("alpha", [-0.01, 1.01, -1e9, float("nan"), float("inf")])
def test_blend_rejects_alpha_outside_unit_interval(alpha: float) -> None:
    with pytest.raises(ValueError):
        intent.blend(np.zeros(3), np.ones(3), alpha)


@FAST
@given(scenes(), st.floats(0.0, 1.0), st.data())
def test_relax_belief_stays_normalised_and_moves_toward_the_prior(
    scene: tuple[FloatArray, ...], rate: float, data: st.DataObject
) -> None:
    belief = scene[0]
    prior_w = data.draw(hnp.arrays(np.float64, belief.shape, elements=st.floats(1e-3, 1.0)))
    prior = prior_w / prior_w.sum()
    out = intent.relax_belief(belief, prior, forget_rate=rate)
    assert out.sum() == pytest.approx(1.0, abs=1e-12)
    before = np.abs(belief - prior).sum()
    after = np.abs(out - prior).sum()
    assert after == pytest.approx((1.0 - rate) * before, abs=1e-12)
    if rate == 1.0:
        np.testing.assert_allclose(out, prior, atol=1e-15)


def test_relax_belief_floor_revives_a_dismissed_hypothesis() -> None:
    belief = np.array([[1.0, 0.0], [0.0, 0.0]])
    out = intent.relax_belief(belief, np.full((2, 2), 0.25), floor=1e-3)
    assert np.all(out > 0.0)
    assert out.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("kwargs", [{"forget_rate": -0.1}, {"forget_rate": 1.5}, {"floor": 0.5}])
def test_relax_belief_rejects_bad_settings(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        intent.relax_belief(np.full((2, 2), 0.25), np.full((2, 2), 0.25), **kwargs)


@pytest.mark.parametrize("shape", [(15, 3), (2, 1), (500, 3)])
def test_confidence_alpha_spans_max_to_min(shape: tuple[int, int]) -> None:
    uniform = np.full(shape, 1.0 / (shape[0] * shape[1]))
    certain = np.zeros(shape)
    certain[-1, 0] = 1.0
    assert intent.confidence_alpha(uniform, alpha_max=0.9, alpha_min=0.3) == pytest.approx(0.9)
    assert intent.confidence_alpha(certain, alpha_max=0.9, alpha_min=0.3) == pytest.approx(0.3)


def test_confidence_alpha_falls_as_the_belief_sharpens() -> None:
    alphas = []
    for peak in np.linspace(1.0 / 30, 1.0, 40):
        belief = np.full((10, 3), (1.0 - peak) / 29)
        belief[4, 1] = peak
        alphas.append(intent.confidence_alpha(belief))
    assert alphas[0] == pytest.approx(1.0)
    assert alphas[-1] == pytest.approx(0.4)
    assert all(a >= b - 1e-12 for a, b in itertools.pairwise(alphas))


def test_uniform_prior_weights_grasp_types() -> None:
    prior = intent.uniform_prior(5, [2.0, 1.0, 1.0])
    assert prior.shape == (5, 3)
    assert prior.sum() == pytest.approx(1.0)
    assert prior[0, 0] == pytest.approx(2 * prior[0, 1])
    with pytest.raises(ValueError):
        intent.uniform_prior(5, [0.0, 0.0])


@FAST
@given(
    hnp.arrays(np.float64, (6, 3), elements=st.floats(0.2, 0.8)),
    hnp.arrays(np.float64, (6,), elements=st.floats(0.003, 0.3)),
)
def test_pad_targets_hover_above_the_top_and_rigid_ones_reach_below_it(
    centres: FloatArray, heights: FloatArray
) -> None:
    kinds = ("rigid", "soft", "soft")
    tgt = intent.grasp_targets(centres, heights, kinds, pad_hover_m=0.01)
    assert tgt.shape == (6, 3, 3)
    np.testing.assert_allclose(tgt[..., :2], np.repeat(centres[:, np.newaxis, :2], 3, axis=1))
    np.testing.assert_allclose(tgt[:, 1, 2], heights + 0.01)
    np.testing.assert_allclose(tgt[:, 2, 2], heights + 0.01)
    rigid_z = tgt[:, 0, 2]
    # The fingertips go below the top face, but never nearer the table than 12 mm.
    tall = heights >= 0.045
    assert np.all(rigid_z[tall] < heights[tall])
    assert np.all(rigid_z >= 0.012 - 1e-12)


def test_grasp_targets_rejects_unknown_kind() -> None:
    with pytest.raises(ValueError):
        intent.grasp_targets(np.zeros((1, 3)), np.array([0.1]), ("suction",))


@FAST
@given(
    scenes(),
    betas,
    hnp.arrays(np.float64, (3,), elements=st.floats(-0.3, 0.3)),
    st.floats(0.0, 0.05),
    st.floats(0.0, 1e-3),
)
def test_the_fused_belief_tick_is_the_posterior_then_the_relaxation_bit_for_bit(
    scene: tuple[FloatArray, ...], beta: float, a_h: FloatArray, forget: float, floor: float
) -> None:
    belief, targets, now, _ = scene
    assume(floor * belief.size <= 1.0)
    dt = 0.01
    prior = np.full(belief.shape, 1.0 / belief.size)
    fused = intent.step_belief_unchecked(belief, targets, now, a_h, dt, beta, prior, forget, floor)
    post = intent.posterior_unchecked(belief, targets, now, now + a_h * dt, beta)
    expected = intent.relax_belief(post, prior, forget_rate=forget, floor=floor)
    assert fused is not None and np.array_equal(fused, expected)


def test_the_fused_belief_tick_refuses_a_posterior_that_is_not_finite() -> None:
    targets = np.zeros((2, 1, 3))
    now = np.zeros((1, 3))
    prior = np.full((2, 1), 0.5)
    a_h = np.full(3, 1.0)
    nan_belief = np.array([[np.nan], [1.0]])
    no_mass = np.zeros((2, 1))
    for belief in (nan_belief, no_mass):
        assert (
            intent.step_belief_unchecked(belief, targets, now, a_h, 0.01, 100.0, prior, 0.0, 0.0)
            is None
        )
