"""hardware/backends."""
