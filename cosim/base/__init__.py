"""Errors, the paper's numbers, optional dependencies, scratch folders, progress displays."""
