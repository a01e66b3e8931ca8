"""Uncertainty evaluation (book ch. 8): MLPU of adjusted quantities."""
