"""Metrics of a rendered cue: its error against the reference, limit excess, vestibular perception."""
