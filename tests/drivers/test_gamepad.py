"""The local gamepad driver: SDL readings → W3C snapshots → the one InputMapping.

The device-level test drives pygame through a real SDL virtual game controller
(``SDL_JoystickAttachVirtual``, SDL ≥ 2.0.14), reached with ctypes in pygame's bundled SDL
library because pygame does not wrap that call.
"""

from __future__ import annotations

import ctypes
import glob
import os
from collections.abc import Iterator
from typing import Any

import pytest

from riso_control.drivers.base import DeviceError
from riso_control.drivers.gamepad import PygameGamepad, snapshot_from_sdl
from riso_control.input_mapping import BUTTON_A, BUTTON_LT, BUTTON_RT, InputMapping

pytestmark = [pytest.mark.gamepad, pytest.mark.timeout(30)]


def test_recorded_sdl_readings_map_to_the_standard_layout() -> None:
    # An Xbox pad as SDL reads it: left stick pushed fully forward (y up is negative), right
    # trigger half in, A held, d-pad left.
    snap = snapshot_from_sdl(
        {"leftx": 0, "lefty": -32768, "rightx": 16384, "righty": 0, "righttrigger": 16384},
        {"a": True, "dpleft": True},
    )
    assert snap.axes == pytest.approx((0.0, -1.0, 0.5, 0.0), abs=1e-4)
    assert snap.buttons[BUTTON_A] == 1.0
    assert snap.buttons[14] == 1.0  # d-pad left
    assert snap.buttons[BUTTON_RT] == pytest.approx(0.5, abs=1e-4)
    assert snap.buttons[BUTTON_LT] == 0.0
    cmd = InputMapping().map(snap, None, 0.01)
    # Stick forward drives +x at full speed; A pressed closes the fingers.
    assert cmd.velocity_mps[0] == pytest.approx(InputMapping().max_speed_mps)
    assert cmd.close and cmd.active


def _sdl_library() -> Any:
    pygame = pytest.importorskip("pygame", reason="pygame missing: pip install 'riso[gamepad]'")
    libs = glob.glob(
        os.path.join(os.path.dirname(pygame.__file__), "..", "pygame.libs", "libSDL2-*")
    )
    if not libs:
        pytest.skip("pygame's bundled SDL2 not found: cannot attach a virtual controller")
    lib = ctypes.CDLL(libs[0])
    if not hasattr(lib, "SDL_JoystickAttachVirtual"):
        pytest.skip("this SDL2 has no virtual joysticks (needs SDL ≥ 2.0.14)")
    lib.SDL_JoystickOpen.restype = ctypes.c_void_p
    lib.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
    lib.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
    return lib


@pytest.fixture
def virtual_pad(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[Any, Any, PygameGamepad]]:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")
    lib = _sdl_library()
    pad = PygameGamepad()
    with pytest.raises(DeviceError, match="no game controller"):
        pad.connect()
    # SDL_JOYSTICK_TYPE_GAMECONTROLLER with 6 axes and 15 buttons gets SDL's built-in
    # "Virtual Controller" mapping (axes leftx…righttrigger, buttons a…dpright in SDL order).
    index = lib.SDL_JoystickAttachVirtual(1, 6, 15, 0)
    assert index >= 0
    joystick = lib.SDL_JoystickOpen(index)
    pad.connect()
    yield lib, joystick, pad
    pad.close()
    lib.SDL_JoystickClose(ctypes.c_void_p(joystick))
    lib.SDL_JoystickDetachVirtual(index)


def test_virtual_controller_reads_through_pygame(
    virtual_pad: tuple[Any, Any, PygameGamepad],
) -> None:
    lib, joystick, pad = virtual_pad
    neutral = pad.read()
    assert neutral is not None and neutral.axes == (0.0, 0.0, 0.0, 0.0)
    lib.SDL_JoystickSetVirtualAxis(joystick, 1, -32768)  # left stick forward
    lib.SDL_JoystickSetVirtualAxis(joystick, 5, 32767)  # right trigger in
    lib.SDL_JoystickSetVirtualButton(joystick, 0, 1)  # A
    lib.SDL_JoystickSetVirtualButton(joystick, 10, 1)  # right shoulder
    lib.SDL_JoystickUpdate()
    snap = pad.read()
    assert snap is not None
    assert snap.axes[1] == pytest.approx(-1.0)
    assert snap.buttons[BUTTON_A] == 1.0 and snap.buttons[5] == 1.0
    assert snap.buttons[BUTTON_RT] == pytest.approx(1.0)
    cmd = InputMapping().map(snap, neutral, 0.01)
    assert cmd.velocity_mps[0] > 0 and cmd.close and cmd.d_pressure_psi > 0
