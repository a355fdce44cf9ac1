"""The FAP toolkit's error types: every bad FAP input raises a FapError (a FapcloneError)."""
from render.errors import FapcloneError


class FapError(FapcloneError):
    """Invalid FAP data or arguments (the toolkit's one documented error type)."""


class FapFileError(FapError):
    """A .fap text file that cannot be read; the message names the file line."""


class FapStreamError(FapError):
    """A .fba bitstream that cannot be decoded at all, or a stream the encoder cannot code."""
