"""The error types of esn-mpc: one base class, one subclass per kind of mistake.

Every error the library raises on purpose derives from :class:`EsnMpcError`, so
``except EsnMpcError`` catches them all; the kinds also derive from the builtin
that names them best (``ValueError``, ``LookupError``, ``RuntimeError``), so code
written against the builtins keeps working. ``mpc`` adds the kinds that only the
controller and the experiment harness raise (:class:`SolverFailure`, unknown
names, checkpoints, run directories).
"""
from __future__ import annotations


class EsnMpcError(Exception):
    """Base class of every error esn-mpc raises on purpose."""


class ConfigError(EsnMpcError, ValueError):
    """A setting is out of its documented range, or two settings contradict each other.

    ``field`` names the setting (``"leak_rate"``), so that a command line can name the flag.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class ShapeError(EsnMpcError, ValueError):
    """An argument has the wrong type, number of dimensions, size, dtype or device."""


class NonFiniteError(ShapeError):
    """An argument holds NaN or infinity where finite values are required (a kind of
    :class:`ShapeError`, so that code catching a bad argument as one catches this too)."""


class CallOrderError(EsnMpcError, RuntimeError):
    """A method was called before the one it needs (``RLS.correct`` before ``RLS.prepare``)."""


class DataWarning(UserWarning):
    """The data cannot support part of what is asked of them: an input that did not move in the
    data a normalisation is taken from, a readout fitted under another normalisation."""
