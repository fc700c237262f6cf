"""Simulation: the ICT face model, synthetic subjects and datasets, the Mitsuba rig, the simulated rigs and the emulated firmware."""
