"""Shared control of a Franka arm with a RISO gripper: the core, the simulator and the drivers."""

# First: decides whether the compiled (mypyc) modules may load, before any of them is imported.
from riso_control import _native  # noqa: F401
