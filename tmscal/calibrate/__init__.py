"""tmscal.calibrate."""
