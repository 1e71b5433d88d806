"""drivers backends."""
