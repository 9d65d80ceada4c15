"""tmscal.plants."""
