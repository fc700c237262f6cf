"""Acquisition: coded-light patterns, capture directories, decoding, triangulation, the rig protocol and its drivers."""
