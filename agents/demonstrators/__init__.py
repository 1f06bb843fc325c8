"""Demonstrators: the named soccer skills that drive teammates' bodies."""
