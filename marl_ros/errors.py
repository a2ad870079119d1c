"""The user-facing error types. Library code raises these (never imports the CLI); the CLI
prints them as one line and exits with status 2."""

from __future__ import annotations


class UserError(Exception):
    """An error caused by the user's input (a bad argument, path, file or value): printed as
    one clear line naming the problem, exit status 2."""
