"""Errors that name the problem and the fix; the command line prints them without a traceback."""

__all__ = ["ConfigError", "DatasetError", "PreforlError", "SuiteError"]


class PreforlError(ValueError):
    """Bad input from the user: the message says what is wrong and how to fix it."""


class ConfigError(PreforlError):
    """An invalid hyperparameter or command-line value."""


class DatasetError(PreforlError):
    """A dataset that is missing or cannot be trained on."""


class SuiteError(PreforlError):
    """An unknown suite or task."""
