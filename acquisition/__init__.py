"""Acquisition: coded-light patterns, decoding, triangulation, surfaces, rig drivers, the streaming pipeline and the console."""
