"""Calibration: camera and projector intrinsics, lens distortion and their stereo pose, from board views under structured light."""
