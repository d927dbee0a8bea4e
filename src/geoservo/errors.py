"""The errors a user's input raises: each message names the field (or file and key) and the fix.

- :class:`ScenarioError`: a bad scenario, option or input; the command line prints it in one
  line and exits 2.
- :class:`FileFormatError`: a target, recording or depth file that is missing, unreadable or
  lacks a key (the one error type of :mod:`geoservo.files`).
"""

from __future__ import annotations


class ScenarioError(ValueError):
    """A scenario, an option or an input is invalid; the message names the field and the fix."""


class FileFormatError(ScenarioError):
    """A target, recording or depth file is missing, unreadable or lacks a key; the message
    names the file and the key."""


__all__ = ["FileFormatError", "ScenarioError"]
