"""The ``state`` message of the operator WebSocket (CONTRACTS.md §4), built from a loop view."""

from __future__ import annotations

from typing import Any

from server.api.schemas import BeliefPublic, StateMessage
from server.loop.control_loop import LoopView


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd)


def state_message(view: LoopView, *, console_id: int | None = None) -> StateMessage:
    """The state as one client sees it.

    Args:
        console_id: the operator socket the message is for. Its ``seq`` is then the last of that
            socket's own frames the loop applied, or -1 while none has been: every console
            numbers its frames from 1, so the loop's last seq from another socket (the previous
            participant's tab, a tab that was taken over) would tell this console its frames had
            been applied when they had not. ``None`` (the REST state) gives the loop's last seq,
            whoever sent it.
    """
    tick = view.tick
    seq = view.seq if console_id is None or view.seq_console_id == console_id else -1
    objects = [
        {
            "name": o.name,
            "grasp": o.grasp,
            "status": o.status,
            "centre_m": [_r(v) for v in o.centre_m],
            "remaining": o.remaining,
        }
        for o in view.objects
    ]
    if tick is None:
        return StateMessage(
            seq=seq,
            t_s=0.0,
            ee=[0.0, 0.0, 0.0],
            velocity=[0.0, 0.0, 0.0],
            force_n=0.0,
            pressure_psi=0.0,
            mode="human",
            alpha=1.0,
            belief=BeliefPublic(objects=[], grasps=[], p=[]),
            estop=False,
            run_status=view.run_status,
            run_id=view.run_id,
            objects=objects,
            alerts=list(view.alerts),
            station=view.station,
        )
    r = tick.record
    trial: dict[str, Any] | None = view.trial
    return StateMessage(
        seq=seq,
        # While a run records, its own clock (seconds since it started, as in its samples).
        t_s=_r(r.t_s if view.run_t_s is None else view.run_t_s, 3),
        ee=[_r(v) for v in r.ee_m],
        velocity=[_r(v) for v in r.a],
        force_n=_r(r.force_n, 2),
        pressure_psi=_r(r.pressure_psi, 2),
        mode=r.mode,
        alpha=_r(r.alpha, 3),
        belief=BeliefPublic(
            objects=list(r.objects),
            grasps=list(r.grasps),
            p=[[_r(v) for v in row] for row in r.belief],
        ),
        estop=r.estop,
        run_status=view.run_status,
        run_id=view.run_id,
        gripper_width_m=_r(r.gripper_width_m),
        pressure_setpoint_psi=_r(r.pressure_setpoint_psi, 2),
        input_active=r.input_active,
        input_fresh=view.input_fresh,
        trial=trial,
        objects=objects,
        top=[{"object": o, "grasp": g, "p": _r(p, 3)} for o, g, p in r.top_hypotheses(3)],
        a_h=[_r(v) for v in r.a_h],
        a_r=[_r(v) for v in r.a_r],
        alerts=list(view.alerts),
        station=view.station,
    )
