"""tmscal.data."""
