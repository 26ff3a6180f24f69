"""Error types raised on bad user input; the CLI prints them as one line and exits 2."""

from __future__ import annotations


class FieldgraphError(Exception):
    """Base class for every error caused by user input (files, configs, arguments)."""


class DatasetError(FieldgraphError):
    """A data file (trajectory, gnss.csv, g2o, run folder) is missing or malformed."""


class CalibrationError(FieldgraphError):
    """A rig / camera calibration is missing or invalid."""


class ConfigError(FieldgraphError):
    """A configuration value is invalid."""


def where(path: object, line: int | None = None, field: str | None = None) -> str:
    """Format a location prefix 'file line N field F: ' for error messages."""
    out = str(path)
    if line is not None:
        out += f" line {line}"
    if field is not None:
        out += f" field {field}"
    return out + ": "
