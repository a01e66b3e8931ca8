"""Calibration: sensor poses from observations of rigid bodies at stations (seed 003's global
calibration; book ch. 5). `plan` reads the plan file, `network` builds the problem from a site,
a plan and observations, `adjust` solves it (sparse Levenberg–Marquardt with an explicit datum,
covariance and data snooping), `output` writes the calibrated site and the report."""
