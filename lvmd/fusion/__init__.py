"""Fusion: observation equations, batched solvers, probe tips, epochs (seed 000, book ch. 3 and 8)."""
