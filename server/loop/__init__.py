"""The real-time loop: the 100 Hz control thread, the per-tick run recorder, the run lifecycle."""
