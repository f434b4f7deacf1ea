"""Intent inference and assistance: the RISO paper's shared-control maths (Eq. 5-8).

The robot keeps a belief b(o, g) over which object o the operator wants and which grasp type g
(the rigid fingers or one of the soft pads) they mean to use. Each operator action updates it with
a noisily-optimal (Boltzmann) likelihood: an action that brings grasp frame g closer to object o is
evidence for (o, g). The robot's own action moves every grasp frame toward its target, weighted by
the belief, and the command sent to the arm blends the two.

All functions are pure and vectorised over hypotheses; positions are in the robot base frame, in
metres. Everything that can overflow is done in log space.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt

from riso_control._jit import entry_point, kernel

FloatArray = npt.NDArray[np.float64]

#: ``"mean"`` is the paper's Eq. 8 (belief-weighted sum over all hypotheses); ``"argmax"`` moves
#: toward the single most likely hypothesis, as the lab's original code did.
AssistMode = Literal["mean", "argmax"]


def _check_hypotheses(belief: FloatArray, targets: FloatArray, grasp_pos: FloatArray) -> None:
    if belief.ndim != 2:
        raise ValueError(f"belief must have shape (N, G), got {belief.shape}")
    n_obj, n_grasp = belief.shape
    if targets.shape != (n_obj, n_grasp, 3):
        raise ValueError(f"targets must have shape ({n_obj}, {n_grasp}, 3), got {targets.shape}")
    if grasp_pos.shape != (n_grasp, 3):
        raise ValueError(f"grasp positions must have shape ({n_grasp}, 3), got {grasp_pos.shape}")


def log_likelihood(
    targets: FloatArray, grasp_pos: FloatArray, next_grasp_pos: FloatArray, beta: float
) -> FloatArray:
    """Log of the noisily-optimal likelihood P(a_H | s, o, g), up to a constant (Eq. 6).

    Args:
        targets: shape (N, G, 3), base frame; where grasp frame g must be to take object o.
        grasp_pos: shape (G, 3), base frame; where each grasp frame is now.
        next_grasp_pos: shape (G, 3), base frame; where it would be after the operator's action.
        beta: rationality β ≥ 0 in 1/m²; 0 means the operator's actions carry no information.

    Returns:
        shape (N, G): β(‖o − s_g‖² − ‖o − s'_g‖²).
    """
    d_now = np.sum((targets - grasp_pos[np.newaxis]) ** 2, axis=-1)
    d_next = np.sum((targets - next_grasp_pos[np.newaxis]) ** 2, axis=-1)
    result: FloatArray = beta * (d_now - d_next)
    return result


def update_belief(
    belief: npt.ArrayLike,
    targets: npt.ArrayLike,
    grasp_pos: npt.ArrayLike,
    next_grasp_pos: npt.ArrayLike,
    beta: float,
) -> FloatArray:
    """Bayesian belief update b'(o, g) ∝ P(a_H | s, o, g) · b(o, g) (the paper's Eq. 5-7).

    Args:
        belief: shape (N, G), probabilities over (object, grasp type); need not be normalised.
        targets: shape (N, G, 3), base frame, metres.
        grasp_pos: shape (G, 3), base frame, metres; each grasp frame now.
        next_grasp_pos: shape (G, 3), base frame, metres; each grasp frame after the action.
        beta: rationality β ≥ 0 (1/m²). Finite results for any β up to well beyond 1e5.

    Returns:
        shape (N, G), the normalised posterior. A zero action (next == now) or β = 0 returns the
        (normalised) prior unchanged.

    Raises:
        ValueError: on mismatched shapes, negative or non-finite β, negative or non-finite
            probabilities, or a belief with no mass.
    """
    b = np.asarray(belief, dtype=np.float64)
    tgt = np.asarray(targets, dtype=np.float64)
    now = np.asarray(grasp_pos, dtype=np.float64)
    nxt = np.asarray(next_grasp_pos, dtype=np.float64)
    _check_hypotheses(b, tgt, now)
    if nxt.shape != now.shape:
        raise ValueError(f"next grasp positions must have shape {now.shape}, got {nxt.shape}")
    if not np.isfinite(beta) or beta < 0.0:
        raise ValueError(f"beta must be a finite number ≥ 0, got {beta}")
    if not np.all(np.isfinite(b)) or np.any(b < 0.0):
        raise ValueError("belief must hold finite probabilities ≥ 0")
    total = float(b.sum())
    if total <= 0.0:
        raise ValueError("belief has no probability mass")
    if beta == 0.0 or np.array_equal(now, nxt):
        # No evidence: return the prior as it was, not a rounding-perturbed copy of it.
        prior: FloatArray = b / total
        return prior
    return posterior_unchecked(b, tgt, now, nxt, beta)


def posterior_unchecked(
    belief: FloatArray,
    targets: FloatArray,
    grasp_pos: FloatArray,
    next_grasp_pos: FloatArray,
    beta: float,
) -> FloatArray:
    """``update_belief`` without its input checks, for the controller's hot path.

    The controller builds its own arrays with the right shapes every tick; the checks would cost
    as much as the maths.
    """
    return _posterior(belief, targets, grasp_pos, next_grasp_pos, float(beta))


@kernel("f8[:, ::1](f8[:, :], f8[:, :, :], f8[:, :], f8[:, :], f8)")
def _posterior(
    belief: FloatArray,
    targets: FloatArray,
    grasp_pos: FloatArray,
    next_grasp_pos: FloatArray,
    beta: float,
) -> FloatArray:  # pragma: no cover
    n_obj, n_grasp = belief.shape
    log_post = np.empty((n_obj, n_grasp))
    top = -math.inf
    for o in range(n_obj):
        for g in range(n_grasp):
            # ‖o−s‖² − ‖o−s'‖² = (s' − s)·(2o − s − s'): no distances to square and subtract.
            gain = 0.0
            for k in range(3):
                now, nxt = grasp_pos[g, k], next_grasp_pos[g, k]
                gain += (2.0 * targets[o, g, k] - (now + nxt)) * (nxt - now)
            b = belief[o, g]
            # A hypothesis with zero prior stays at -inf and so at exactly zero.
            log_b = math.log(b) if b > 0.0 else (-math.inf if b == 0.0 else math.nan)
            value = log_b + beta * gain
            log_post[o, g] = value
            if value > top:
                top = value
    # Log-sum-exp: subtracting the maximum keeps exp() in range for any β. A NaN anywhere (or
    # no finite hypothesis at all) leaves the whole result NaN, for the caller to refuse.
    total = 0.0
    for o in range(n_obj):
        for g in range(n_grasp):
            value = math.exp(log_post[o, g] - top)
            log_post[o, g] = value
            total += value
    for o in range(n_obj):
        for g in range(n_grasp):
            log_post[o, g] /= total
    return log_post


def relax_belief(
    belief: FloatArray, prior: FloatArray, *, forget_rate: float = 0.0, floor: float = 0.0
) -> FloatArray:
    """Let the belief drift back toward the prior so the operator can change their mind.

    Without this, after a few seconds of motion toward one object the posterior of every other
    hypothesis is so small that it would take as long again to move it back.

    Args:
        belief: shape (N, G), normalised.
        prior: shape (N, G), normalised.
        forget_rate: fraction in [0, 1] of the prior mixed in per call (per control tick).
        floor: lower bound on every hypothesis' probability before renormalising, in [0, 1/(N·G)].

    Returns:
        shape (N, G), normalised.
    """
    if not 0.0 <= forget_rate <= 1.0:
        raise ValueError(f"forget_rate must be in [0, 1], got {forget_rate}")
    if not 0.0 <= floor * belief.size <= 1.0:
        raise ValueError(f"floor must be in [0, 1/(N·G)], got {floor}")
    if belief.shape != prior.shape:
        raise ValueError(f"belief {belief.shape} and prior {prior.shape} differ in shape")
    return _relax(belief, prior, float(forget_rate), float(floor))


@kernel("f8[:, ::1](f8[:, :], f8[:, :], f8, f8)")
def _relax(
    belief: FloatArray, prior: FloatArray, forget_rate: float, floor: float
) -> FloatArray:  # pragma: no cover
    n_obj, n_grasp = belief.shape
    out = np.empty((n_obj, n_grasp))
    total = 0.0
    for o in range(n_obj):
        for g in range(n_grasp):
            value = belief[o, g]
            if forget_rate != 0.0:
                value = (1.0 - forget_rate) * value + forget_rate * prior[o, g]
            if floor > 0.0:
                value = max(value, floor)
            out[o, g] = value
            total += value
    for o in range(n_obj):
        for g in range(n_grasp):
            out[o, g] /= total
    return out


def step_belief_unchecked(
    belief: FloatArray,
    targets: FloatArray,
    grasp_pos: FloatArray,
    a_h: FloatArray,
    dt_s: float,
    beta: float,
    prior: FloatArray,
    forget_rate: float,
    floor: float,
) -> FloatArray | None:
    """One tick of the belief, for the controller's hot path: the posterior after the operator's
    action ``a_h`` [m/s] held for ``dt_s`` (``update_belief`` with next = pos + a_h·dt), then
    :func:`relax_belief`; ``None`` when the posterior is not finite (the caller keeps its belief).

    The same arithmetic as those functions, in one compiled call: each call into a kernel costs
    more than the maths on 15 × 3 hypotheses. No checks, not even of the arrays' types (the
    kernel's entry point, :func:`riso_control._jit.entry_point`): every array must be float64
    of the shapes above, as the controller's own are. The controller validates its
    ``forget_rate`` and ``floor`` when it takes its objects.
    """
    out, ok = step_belief_entry(
        belief, targets, grasp_pos, a_h, float(dt_s), float(beta), prior, forget_rate, floor
    )
    return out if ok else None


@kernel("Tuple((f8[:, ::1], b1))(f8[:, :], f8[:, :, :], f8[:, :], f8[:], f8, f8, f8[:, :], f8, f8)")
def _step_belief(
    belief: FloatArray,
    targets: FloatArray,
    grasp_pos: FloatArray,
    a_h: FloatArray,
    dt_s: float,
    beta: float,
    prior: FloatArray,
    forget_rate: float,
    floor: float,
) -> tuple[FloatArray, bool]:  # pragma: no cover
    n_grasp = grasp_pos.shape[0]
    nxt = np.empty((n_grasp, 3))
    for g in range(n_grasp):
        for k in range(3):
            nxt[g, k] = grasp_pos[g, k] + a_h[k] * dt_s
    post = _posterior(belief, targets, grasp_pos, nxt, beta)
    for v in post.ravel():
        if not math.isfinite(v):
            return post, False
    return _relax(post, prior, forget_rate, floor), True


def assist_action(
    belief: npt.ArrayLike,
    targets: npt.ArrayLike,
    grasp_pos: npt.ArrayLike,
    *,
    mode: AssistMode = "mean",
) -> FloatArray:
    """The robot's action a_R = Σ_o Σ_g b(o, g) · (targets[o, g] − grasp_pos[g]) (Eq. 8).

    Args:
        belief: shape (N, G), normalised.
        targets: shape (N, G, 3), base frame, metres.
        grasp_pos: shape (G, 3), base frame, metres.
        mode: ``"mean"`` (the paper) or ``"argmax"`` (only the most likely hypothesis).

    Returns:
        shape (3,), a displacement in metres in the base frame.
    """
    b = np.asarray(belief, dtype=np.float64)
    tgt = np.asarray(targets, dtype=np.float64)
    pos = np.asarray(grasp_pos, dtype=np.float64)
    _check_hypotheses(b, tgt, pos)
    return assist_unchecked(b, tgt, pos, mode)


def assist_unchecked(
    b: FloatArray, tgt: FloatArray, pos: FloatArray, mode: AssistMode = "mean"
) -> FloatArray:
    """``assist_action`` without its input checks, for the controller's hot path: float64
    arrays of its shapes only (the kernel's entry point checks not even their types)."""
    if mode == "argmax":
        o, g = np.unravel_index(int(np.argmax(b)), b.shape)
        best: FloatArray = tgt[o, g] - pos[g]
        return best
    if mode != "mean":
        raise ValueError(f"unknown assistance mode {mode!r}")
    return _assist_mean_entry(b, tgt, pos)


@kernel("f8[::1](f8[:, :], f8[:, :, :], f8[:, :])")
def _assist_mean(b: FloatArray, tgt: FloatArray, pos: FloatArray) -> FloatArray:  # pragma: no cover
    out = np.zeros(3)
    n_obj, n_grasp = b.shape
    for o in range(n_obj):
        for g in range(n_grasp):
            w = b[o, g]
            for k in range(3):
                out[k] += w * (tgt[o, g, k] - pos[g, k])
    return out


# The kernels' compiled calls without the dispatcher's typing, for the hot path's own float64
# arrays (see entry_point). step_belief_entry returns (posterior, finite): the controller,
# compiled itself, calls it directly, since a Python frame between costs as much as the
# dispatcher did.
step_belief_entry = entry_point(_step_belief)
_assist_mean_entry = entry_point(_assist_mean)


def blend(a_h: npt.ArrayLike, a_r: npt.ArrayLike, alpha: float) -> FloatArray:
    """Arbitrate between operator and robot: a = α·a_H + (1 − α)·a_R.

    Args:
        a_h: the operator's action.
        a_r: the robot's action, same shape and units.
        alpha: the operator's share in [0, 1]; 1 is pure teleoperation.

    Raises:
        ValueError: when α is outside [0, 1] or not finite.
    """
    if not (np.isfinite(alpha) and 0.0 <= alpha <= 1.0):
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    h = np.asarray(a_h, dtype=np.float64)
    r = np.asarray(a_r, dtype=np.float64)
    if h.shape != r.shape:
        raise ValueError(f"a_h {h.shape} and a_r {r.shape} must have the same shape")
    result: FloatArray = alpha * h + (1.0 - alpha) * r
    return result


def confidence(belief: FloatArray) -> float:
    """How sure the belief is, in [0, 1]: 0 for uniform, 1 when one hypothesis holds all mass."""
    k = belief.size
    if k <= 1:
        return 1.0
    return float((np.max(belief) - 1.0 / k) / (1.0 - 1.0 / k))


def confidence_alpha(
    belief: FloatArray,
    *,
    alpha_max: float = 1.0,
    alpha_min: float = 0.4,
    confidence_lo: float = 0.2,
    confidence_hi: float = 0.8,
) -> float:
    """Confidence-based arbitration (Dragan & Srinivasa 2013, "A policy-blending formalism").

    The robot takes over more of the command as it grows sure of the goal: α falls linearly from
    ``alpha_max`` at ``confidence_lo`` to ``alpha_min`` at ``confidence_hi``.
    """
    if not 0.0 <= alpha_min <= alpha_max <= 1.0:
        raise ValueError("need 0 ≤ alpha_min ≤ alpha_max ≤ 1")
    if not confidence_lo < confidence_hi:
        raise ValueError("need confidence_lo < confidence_hi")
    c = confidence(belief)
    ramp = min(1.0, max(0.0, (c - confidence_lo) / (confidence_hi - confidence_lo)))
    return alpha_max - (alpha_max - alpha_min) * ramp


def uniform_prior(n_objects: int, grasp_weights: npt.ArrayLike) -> FloatArray:
    """A prior b⁰(o, g) uniform over objects with per-grasp-type weights (favour common grasps).

    Args:
        n_objects: N.
        grasp_weights: shape (G,), non-negative, not all zero.

    Returns:
        shape (N, G), normalised.
    """
    w = np.asarray(grasp_weights, dtype=np.float64)
    if w.ndim != 1 or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("grasp weights must be a non-negative vector with positive sum")
    prior = np.tile(w, (n_objects, 1))
    result: FloatArray = prior / prior.sum()
    return result


def grasp_targets(
    centres_m: FloatArray,
    heights_m: FloatArray,
    grasp_kinds: tuple[str, ...],
    *,
    pad_hover_m: float = 0.01,
    finger_depth_m: float = 0.03,
    table_z_m: float = 0.0,
    min_finger_z_m: float = 0.012,
) -> FloatArray:
    """Where each grasp frame has to go for each object, depending on the grasp type.

    A pad hovers just above the object's top face (the operator then presses down to preload it);
    the rigid fingers straddle the object's centre, their tips ``finger_depth_m`` below its top but
    never closer to the table than ``min_finger_z_m``.

    Args:
        centres_m: shape (N, 3), base frame; object footprint centres on the table (z ignored).
        heights_m: shape (N,), object heights above the table.
        grasp_kinds: length G, each ``"rigid"`` or ``"soft"``.

    Returns:
        shape (N, G, 3), base frame, metres.
    """
    n = centres_m.shape[0]
    targets = np.empty((n, len(grasp_kinds), 3))
    top_z = table_z_m + heights_m
    for g, kind in enumerate(grasp_kinds):
        targets[:, g, :2] = centres_m[:, :2]
        if kind == "rigid":
            targets[:, g, 2] = np.maximum(top_z - finger_depth_m, table_z_m + min_finger_z_m)
        elif kind == "soft":
            targets[:, g, 2] = top_z + pad_hover_m
        else:
            raise ValueError(f"unknown grasp kind {kind!r}")
    return targets
