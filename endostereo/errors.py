"""Errors meant for the user. The CLI prints their message without a traceback."""


class EndostereoError(Exception):
    """Base class of every error endostereo raises on purpose."""


class InputError(EndostereoError, ValueError):
    """Bad input: a missing or unreadable file, wrong sizes, mismatched frame counts, ..."""


class CalibrationError(EndostereoError):
    """A calibration that cannot be read, found or solved."""
