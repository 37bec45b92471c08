"""The error classes every layer may raise, at the bottom of the package (standard library only)."""

__all__ = ["UsageError"]


class UsageError(Exception):
    """A command-line value is malformed or out of range (exit status 2)."""
