"""The one error type of fapclone: bad input becomes a FapcloneError with a one-line message.

The CLI prints `fapclone: <message>` on stderr and exits with status 2 for any FapcloneError.
"""


class FapcloneError(ValueError):
    """Invalid input (file, argument, array) detected by fapclone; the message is one line."""
