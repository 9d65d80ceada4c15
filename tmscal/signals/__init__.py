"""tmscal.signals."""
