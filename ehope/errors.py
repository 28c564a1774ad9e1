"""User-facing errors: the CLI prints these as one clear line instead of a traceback."""


class EhopeError(Exception):
    """Base class for errors caused by user input (files, arguments, checkpoints)."""


class DataError(EhopeError, ValueError):
    """A dataset, table or point-cloud file is missing, malformed or inconsistent."""


class CheckpointError(EhopeError, ValueError):
    """A checkpoint is missing, corrupt or does not fit the model/config."""


class ConfigError(EhopeError, ValueError):
    """A config file or option has an invalid value."""
