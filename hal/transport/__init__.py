"""transport backends."""
