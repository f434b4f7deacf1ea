"""The RISO user study: its protocol, simulated participants, analysis and figures."""

# The compiled-module guard (riso_control._native) must run before studies.participants loads.
import riso_control  # noqa: F401
