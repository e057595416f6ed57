"""Simulated bench: the world (needle, tissue, probe stage) and the ultrasound renderer."""
