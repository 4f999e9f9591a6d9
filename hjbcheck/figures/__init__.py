"""Figures: per run, per study, training curves, and the drawing primitives they share."""
