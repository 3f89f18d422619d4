"""Typed exceptions of granjax. Every error a user can trigger derives from GranjaxError.

The command line maps them to exit codes: :class:`DataError`, :class:`ParameterError` and
:class:`OutputError` are bad input (exit 2); :class:`FitError` and :class:`NoSolutionError` a fit
or model that failed (exit 1). Messages are safe to print: :func:`granjax._text.safe` escapes
control characters and cuts long tokens wherever user text (a column name, a value, a path) is
quoted in them.
"""


class GranjaxError(Exception):
    """Base class of all granjax errors."""


class NoSolutionError(GranjaxError, ValueError):
    """The model has no physical (positive, decaying) solution for these parameters."""


class ParameterError(GranjaxError, ValueError):
    """A parameter value or option is outside what the model accepts."""


class DataError(GranjaxError, ValueError):
    """Input data (a table, a scene file) is malformed; the message names file, row, column."""


class OutputError(GranjaxError, OSError):
    """The output folder cannot be used: it holds files granjax did not write, is a file, or
    cannot be written. Nothing was changed on disk."""


class FitError(GranjaxError, RuntimeError):
    """A fit could not be set up or run (a fit that ran but did not converge is not an
    exception: its result says so, see ``SceneResult.status``)."""
