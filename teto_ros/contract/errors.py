"""The contract's error types."""

from __future__ import annotations


class ConversionError(ValueError):
    """A message could not be converted (wrong encoding, size, missing field ...)."""


class CdrError(ConversionError):
    """Serialised bytes that are not a well-formed message of the expected type."""
