"""A gamepad plugged into the console's machine, read with pygame (SDL2).

SDL's GameController API already maps hundreds of pads (Xbox, PlayStation, 8BitDo, ...) to one
named layout through its controller database; ``snapshot_from_sdl`` turns that layout into the
W3C "standard" snapshot the browser sends, so the local pad goes through the same
``InputMapping`` and drives the robot exactly as the browser console does.

pygame is imported in ``connect()`` (the ``gamepad`` extra installs it). It needs no window:
set ``SDL_VIDEODRIVER=dummy`` on a headless machine (done here when no display is set).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

from riso_control.drivers.base import DeviceError, InputDevice, import_sdk
from riso_control.input_mapping import N_AXES, N_BUTTONS, GamepadSnapshot

log = logging.getLogger(__name__)

#: SDL GameController axis names, in W3C standard axis order (0/1 left x/y, 2/3 right x/y).
SDL_STICK_AXES: tuple[str, ...] = ("leftx", "lefty", "rightx", "righty")
#: W3C standard button index → SDL GameController button (or trigger axis) name.
SDL_BUTTONS: tuple[str, ...] = (
    "a",
    "b",
    "x",
    "y",
    "leftshoulder",
    "rightshoulder",
    "lefttrigger",  # an axis in SDL (0…32767), a 0…1 analog button in W3C
    "righttrigger",
    "back",
    "start",
    "leftstick",
    "rightstick",
    "dpup",
    "dpdown",
    "dpleft",
    "dpright",
    "guide",
)
SDL_AXIS_MAX = 32767.0


def snapshot_from_sdl(axes: Mapping[str, int], buttons: Mapping[str, bool]) -> GamepadSnapshot:
    """The W3C standard snapshot of one SDL GameController reading.

    Args:
        axes: SDL axis name → raw value (sticks −32768…32767, y down positive as in W3C;
            triggers 0…32767). Missing axes read as 0.
        buttons: SDL button name → pressed. Missing buttons read as released.
    """
    stick = tuple(max(-1.0, min(1.0, axes.get(name, 0) / SDL_AXIS_MAX)) for name in SDL_STICK_AXES)
    out: list[float] = []
    for name in SDL_BUTTONS:
        if name.endswith("trigger"):
            out.append(max(0.0, min(1.0, axes.get(name, 0) / SDL_AXIS_MAX)))
        else:
            out.append(1.0 if buttons.get(name, False) else 0.0)
    assert len(stick) == N_AXES and len(out) == N_BUTTONS
    return GamepadSnapshot(stick, tuple(out))


class PygameGamepad(InputDevice):
    """The first (or the ``index``-th) game controller SDL knows, as an ``InputDevice``.

    ``read()`` returns None when the pad is unplugged; it reattaches to a pad plugged back in.
    """

    def __init__(self, index: int = 0, name: str | None = None) -> None:
        self.index = index
        self.name = name or f"local gamepad #{index}"
        self._pg: Any = None
        self._ctl_mod: Any = None
        self._controller: Any = None

    def connect(self) -> None:
        """Start SDL's controller subsystem and open the pad.

        Raises:
            DeviceMissingSDK: pygame is not installed.
            DeviceError: no game controller at ``index``.
        """
        if self._controller is not None:
            return
        if not os.environ.get("DISPLAY"):
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        pg = import_sdk("pygame", device="the local gamepad", package="pygame", extra="gamepad")
        ctl = import_sdk(
            "pygame._sdl2.controller", device="the local gamepad", package="pygame", extra="gamepad"
        )
        # Joystick events keep flowing without a focused window (the console runs headless).
        os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
        pg.display.init()
        pg.joystick.init()
        ctl.init()
        self._pg, self._ctl_mod = pg, ctl
        if not self._open():
            raise DeviceError(
                f"{self.name}: no game controller found ({pg.joystick.get_count()} joysticks "
                "seen; is it plugged in and in SDL's controller database?)"
            )

    def _open(self) -> bool:
        pg, ctl = self._pg, self._ctl_mod
        pg.event.pump()
        pads = [i for i in range(pg.joystick.get_count()) if ctl.is_controller(i)]
        if self.index >= len(pads):
            return False
        self._controller = ctl.Controller(pads[self.index])
        log.info("%s: %s", self.name, self._controller.name)
        return True

    def close(self) -> None:
        if self._controller is not None:
            self._controller.quit()
            self._controller = None

    def read(self) -> GamepadSnapshot | None:
        if self._pg is None:
            return None
        self._pg.event.pump()
        c = self._controller
        if c is None or not c.attached():
            self._controller = None
            if not self._open():
                return None
            c = self._controller
        return self._read(c)

    def _read(self, c: Any) -> GamepadSnapshot:
        pg = self._pg
        axes = {
            "leftx": c.get_axis(pg.CONTROLLER_AXIS_LEFTX),
            "lefty": c.get_axis(pg.CONTROLLER_AXIS_LEFTY),
            "rightx": c.get_axis(pg.CONTROLLER_AXIS_RIGHTX),
            "righty": c.get_axis(pg.CONTROLLER_AXIS_RIGHTY),
            "lefttrigger": c.get_axis(pg.CONTROLLER_AXIS_TRIGGERLEFT),
            "righttrigger": c.get_axis(pg.CONTROLLER_AXIS_TRIGGERRIGHT),
        }
        buttons = {
            name: bool(c.get_button(getattr(pg, f"CONTROLLER_BUTTON_{const}")))
            for name, const in _BUTTON_CONSTANTS.items()
        }
        return snapshot_from_sdl(axes, buttons)


_BUTTON_CONSTANTS: dict[str, str] = {
    "a": "A",
    "b": "B",
    "x": "X",
    "y": "Y",
    "leftshoulder": "LEFTSHOULDER",
    "rightshoulder": "RIGHTSHOULDER",
    "back": "BACK",
    "start": "START",
    "leftstick": "LEFTSTICK",
    "rightstick": "RIGHTSTICK",
    "dpup": "DPAD_UP",
    "dpdown": "DPAD_DOWN",
    "dpleft": "DPAD_LEFT",
    "dpright": "DPAD_RIGHT",
    "guide": "GUIDE",
}
