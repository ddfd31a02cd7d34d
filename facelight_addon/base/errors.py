"""One exception type for bad input, so the CLI and the operators can report one clear line."""

from __future__ import annotations


class FaceLightError(Exception):
    """Bad input or an impossible request, worded for the user.

    `where` names the file (and JSON path or field) at fault; `str(err)` is the one line shown.
    """

    def __init__(self, message: str, where: str | None = None):
        self.message = message
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)
