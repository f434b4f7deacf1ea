"""The viser 3D view: the pure scene model, recorded-run replay, robot meshes and the viewer app."""
