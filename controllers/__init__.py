"""Control laws (pure) and the loops that bind them to devices."""
