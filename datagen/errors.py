"""One error type for every user-facing failure, so the CLI can print it without a traceback."""


class DatagenError(Exception):
    """A problem with the user's input or environment; the message names file, field and fix."""
