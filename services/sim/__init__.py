"""Simulated fish: the CPG (eq. 1-2), the surrogate of Table 1 (eq. 5-7) and the sim service."""
