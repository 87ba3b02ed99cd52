"""Errors meant for the user: the CLI prints their message without a traceback."""


class UserFacingError(Exception):
    """Base class of errors that name a file (or input) and the problem with it."""


class DataError(UserFacingError, ValueError):
    """A data file is missing, corrupt, or does not contain what was asked for."""


class CheckpointError(UserFacingError, ValueError):
    """A checkpoint is missing tensors, has extra or mis-shaped ones, or cannot be read."""


class SettingsError(UserFacingError, ValueError):
    """A setting (``--set key=value``, a command-line option, a config field) has a bad type or value;
    the message names the key, the value and what is allowed."""
