"""Errors raised for bad input. Each message names the file, tensor or value at fault."""


class WildPoseError(Exception):
    """Base class of the toolkit's own errors."""


class InputError(WildPoseError, ValueError):
    """An input (array, tensor, option or file content) is malformed."""


class MissingInputError(WildPoseError, FileNotFoundError):
    """A file or folder that an input names does not exist."""


class OutputExistsError(WildPoseError, FileExistsError):
    """An output would overwrite an existing one and overwrite was not asked for."""


class MissingPackageError(WildPoseError, ImportError):
    """An optional package that a requested feature needs is not installed."""
