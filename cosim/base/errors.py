"""The error classes every layer may raise, at the bottom of the package (standard library only)."""

__all__ = ["UsageError", "ConfigurationError"]


class UsageError(Exception):
    """A command-line value is malformed or out of range (exit status 2)."""


class ConfigurationError(ValueError):
    """The system is wired or parameterised wrongly; the message lists what would be valid."""
