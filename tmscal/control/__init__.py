"""tmscal.control."""
