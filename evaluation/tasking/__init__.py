"""Gaze tasking harnesses: paper 001's range from a box (Table II) on the in-process simulator
with the shipped detector, against the colour-based baseline."""
