"""Geometry: the plain surface types (RangeGrid, Surface) and mesh geometry every floor above builds on."""
