"""Evaluation of the tracker against data with a ground truth (BROAD recordings, the simulation)."""
