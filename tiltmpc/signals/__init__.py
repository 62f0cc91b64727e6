"""Acceleration signals: the Signal type, CSV reading, log importers, the thesis signals and manoeuvres."""
