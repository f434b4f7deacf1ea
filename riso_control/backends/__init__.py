"""Station backends: what moves, behind one ``Backend`` shape: the simulator (``sim``) or the
rig's devices (``rig``), both read by the controller through ``riso_control.station``.
"""
