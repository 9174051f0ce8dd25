"""Procedural indoor scenes with movable objects, rendered with Mitsuba 3 (paper section 5)."""
