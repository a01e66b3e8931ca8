"""The wire contract's own example observation (DESIGN.md §5)."""

DESIGN_EXAMPLE = {"schema": "lvm.obs/1", "site": "lab", "sensor": "lt-1", "target": "A",
                  "t_ns": 1765580000123456789, "seq": 42, "kind": "hybrid",
                  "d": 3.21040, "theta": 0.52360, "phi": 0.10000,
                  "cov": [[1e-10, 0, 0], [0, 2e-10, 0], [0, 0, 2e-10]],
                  "raw": {"emscon": {"dVal1": 1.0}}, "t_device": 123456, "t_host_ns": 1765580000123460000,
                  "flags": []}
