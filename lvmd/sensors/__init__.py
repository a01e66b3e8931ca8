"""Sensor models: a device's raw quantities ↔ (θ, φ) with covariance (cameras, rotary lasers).

Shared by drivers (which convert what they read) and fusion (which may recompute from raw); they
know neither bytes nor the fusion engine."""
