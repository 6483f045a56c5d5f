"""The package's errors: each subclasses a built-in so callers can catch either."""

from __future__ import annotations


class SandwichError(Exception):
    """Base class of every error this package raises on purpose."""


class ModelError(SandwichError, ValueError):
    """A model file or model parameters are invalid; the message names the key."""


class ConfigError(SandwichError, ValueError):
    """An estimator or node configuration value is invalid; the message names it."""


class BagError(SandwichError, OSError):
    """A bag cannot be read or written; the message names the file."""
