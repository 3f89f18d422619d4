"""Typed exceptions of granjax. Every error a user can trigger derives from GranjaxError."""


class GranjaxError(Exception):
    """Base class of all granjax errors."""


class NoSolutionError(GranjaxError, ValueError):
    """The model has no physical (positive, decaying) solution for these parameters."""


class ParameterError(GranjaxError, ValueError):
    """A parameter value or option is outside what the model accepts."""


class DataError(GranjaxError, ValueError):
    """Input data (a table, a scene file) is malformed; the message names file, row, column."""


class FitError(GranjaxError, RuntimeError):
    """A fit could not be set up or run."""
