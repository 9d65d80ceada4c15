"""tmscal.identify."""
