"""Reading a FAP stream from either file form: ASCII `.fap` or the `.fba` low-delay bitstream."""
from __future__ import annotations

from pathlib import Path

from .codec import decode
from .fapfile import read_fap
from .stream import FapStream, range_warnings

#: First bytes of a `.fba` bitstream (the visual object sequence start code).
FBA_MAGIC = b"\x00\x00\x01\xba"


def read_stream(path) -> tuple[FapStream, list[str]]:
    """(stream, warnings) of a `.fap` or `.fba` file (by suffix, else by its first bytes): the
    decoder's warnings, then one per field holding values outside the standard's range (read as
    they are, `stream.range_warnings`)."""
    p = Path(path)
    with open(p, "rb") as f:
        head = f.read(4)
    if p.suffix.lower() == ".fba" or head == FBA_MAGIC:
        res = decode(p.read_bytes())
        return res.stream, list(res.warnings) + range_warnings(res.stream)
    s = read_fap(p)
    return s, range_warnings(s)
