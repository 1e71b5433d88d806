"""cameras backends."""
