"""Simulation: the ICT face model, synthetic subjects and datasets, the Mitsuba rig and the emulated rig firmware."""
