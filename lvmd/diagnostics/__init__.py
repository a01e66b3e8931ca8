"""On-line diagnostics of fused epochs (book ch. 6)."""
