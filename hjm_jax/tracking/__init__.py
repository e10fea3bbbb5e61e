"""Tracking: validated options, the jitted programs, the host stream, `track` / `track_batch`."""
