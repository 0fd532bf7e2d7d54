"""Guidance: Bezier paths, projection, the observation [t_a, v, d, alpha, beta], reward,
termination, metrics, the curve generator and the guidance service."""
