"""ASCII .fap files: a tolerant reader (every real-world variant of MPEG4_FAP.md) and a v2.1 writer.

Format: optional `#` comment lines; header `<version> <name> <fps> <nframes>`; then per frame a
mask line (68 × 0/1 for FAP 1..68) and a value line (frame number, then the masked FAPs' values in
FAP order; FAP 1 takes 4 integers, FAP 2 takes 6, every other FAP one).

Accepted variants: CRLF, tabs, trailing spaces, blank lines; a name with spaces or a Windows path
(first token = version, last two = fps and nframes); version 2.0/2.1/2.2; 69-entry masks (the
trailing entry ignored); FAP 1/2 with a single value (read as select1, other fields 0, blend 63);
frames numbered from 1 with nframes = last frame number (renumbered from 0); mid-stream mask
changes; no header (fps 25) or a one-number header (a version if it is 2.x, else the fps); values
outside the standard's ranges (FAP 1/2 fields, low-level FAPs beyond ±31·60·QP: kept as they are,
counted by `stream.out_of_range`). Anything else (a token that is not an integer, an integer
beyond ±(2^31 − 1), a line that does not fit its mask) raises FapFileError naming the line.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from render.files import atomic_write

from .errors import FapFileError
from .stream import VALUE_LIMIT, FapStream
from .tables import N_FAPS

VERSIONS = ("2.0", "2.1", "2.2")


def read_fap(path: str | os.PathLike) -> FapStream:
    """Read a .fap file (FapFileError on a missing or malformed file)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise FapFileError(f"cannot read FAP file {path}: {e.strerror or e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    return parse_fap(text, str(path))


def _int(tok: str, where: str) -> int:
    try:
        v = int(tok)
    except ValueError:
        raise FapFileError(f"{where}: {tok[:20]!r} is not an integer") from None
    if abs(v) > VALUE_LIMIT:
        raise FapFileError(f"{where}: value {tok[:20]} out of range")
    return v


def _header(tokens: list[str], where: str) -> tuple[str, str, float, int | None]:
    """(version, name, fps, nframes) from a header line's tokens."""
    def num(t):
        try:
            v = float(t)
        except ValueError:
            return None
        return v if np.isfinite(v) else None

    if len(tokens) == 1:
        v = num(tokens[0])
        if v is None:
            raise FapFileError(f"{where}: header {tokens[0][:20]!r} is not a number")
        if tokens[0] in VERSIONS:
            return tokens[0], "", 25.0, None
        return "2.1", "", v, None
    version = tokens[0]
    if version not in VERSIONS and num(version) is None:
        raise FapFileError(f"{where}: header must start with the version (2.0, 2.1, 2.2), got {version[:20]!r}")
    if version not in VERSIONS:
        raise FapFileError(f"{where}: unsupported .fap version {version[:20]}")
    if len(tokens) == 2:
        v = num(tokens[1])
        return (version, "", v, None) if v is not None else (version, tokens[1], 25.0, None)
    fps, nframes = num(tokens[-2]), num(tokens[-1])
    if fps is None or nframes is None or nframes != int(nframes) or nframes < 0:
        raise FapFileError(f"{where}: header must end with '<fps> <nframes>'")
    return version, " ".join(tokens[1:-2]), fps, int(nframes)


def _is_mask(tokens: list[str]) -> bool:
    return len(tokens) in (N_FAPS, N_FAPS + 1) and all(t in ("0", "1") for t in tokens)


def parse_fap(text: str, source: str = "<text>") -> FapStream:
    """Parse .fap text (see the module docstring); FapFileError naming `source` and the line."""
    lines = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines())]
    lines = [(n, t) for n, t in lines if t and not t[0].startswith("#")]
    version, name, fps, nframes = "2.1", "", 25.0, None
    if lines and not _is_mask(lines[0][1]):
        n, t = lines.pop(0)
        version, name, fps, nframes = _header(t, f"{source}:{n}")
    if not (0 < fps < 1e6):
        raise FapFileError(f"{source}: frame rate must be positive, got {fps}")
    if len(lines) % 2:
        raise FapFileError(f"{source}:{lines[-1][0]}: mask line without a value line")
    frames, masks, values, vis, exp = [], [], [], [], []
    for k in range(0, len(lines), 2):
        (nm, mt), (nv, vt) = lines[k], lines[k + 1]
        if not _is_mask(mt):
            raise FapFileError(f"{source}:{nm}: expected a mask line of 68 (or 69) 0/1 entries, "
                               f"got {len(mt)} tokens")
        mask = np.array([t == "1" for t in mt[:N_FAPS]])
        where = f"{source}:{nv}"
        ints = [_int(t, where) for t in vt]
        low = int(mask[2:].sum())
        sizes = [(a, b) for a in ((4, 1) if mask[0] else (0,)) for b in ((6, 1) if mask[1] else (0,))]
        fit = [(a, b) for a, b in sizes if 1 + a + b + low == len(ints)]
        if not fit:
            raise FapFileError(f"{where}: value line has {len(ints)} numbers, the mask needs "
                               f"{1 + sizes[0][0] + sizes[0][1] + low} (frame number + values)")
        a, b = fit[0]
        v, e = [0, 0, 63, 0], [0, 0, 0, 0, 0, 0]
        if a:
            v = ints[1:5] if a == 4 else [ints[1], 0, 63, 0]
        if b:
            e = ints[1 + a:7 + a] if b == 6 else [ints[1 + a], 0, 0, 0, 0, 0]
        row = np.zeros(N_FAPS, np.int64)
        row[np.flatnonzero(mask[2:]) + 2] = ints[1 + a + b:]
        frames.append(ints[0]), masks.append(mask), values.append(row), vis.append(v), exp.append(e)
    frames = np.array(frames, np.int64)
    if len(frames) and frames[0] == 1 and nframes is not None and frames[-1] == nframes:
        frames -= 1  # 1-based numbering
    if len(frames) and (frames[0] < 0 or np.any(np.diff(frames) <= 0)):
        bad = 0 if frames[0] < 0 else int(np.flatnonzero(np.diff(frames) <= 0)[0]) + 1
        raise FapFileError(f"{source}:{lines[2 * bad + 1][0]}: frame numbers must be >= 0 and increasing")
    if nframes is not None and len(frames) and frames[-1] >= max(nframes, 1):
        raise FapFileError(f"{source}:{lines[-1][0]}: frame {frames[-1]} beyond the header's "
                           f"{nframes} frames")
    try:
        return FapStream(fps, frames, np.array(masks).reshape(-1, N_FAPS),
                         np.array(values).reshape(-1, N_FAPS), np.array(vis).reshape(-1, 4),
                         np.array(exp).reshape(-1, 6), name, version)
    except FapFileError:
        raise
    except Exception as e:  # FapError from validation: name the file
        raise FapFileError(f"{source}: {e}") from None


def format_fap(s: FapStream) -> str:
    """The stream as .fap version 2.1 text (68-entry masks, FAP 1 with 4 values, FAP 2 with 6)."""
    fps = f"{s.fps:g}" if s.fps != int(s.fps) else str(int(s.fps))
    nframes = int(s.frames[-1]) + 1 if s.n_frames else 0
    name = "_".join(s.name.split()) or "fapclone"
    out = [f"2.1 {name} {fps} {nframes}"]
    for i in range(s.n_frames):
        m = s.masks[i]
        out.append(" ".join("1" if b else "0" for b in m))
        vals = [int(s.frames[i])]
        if m[0]:
            vals += s.viseme[i].tolist()
        if m[1]:
            vals += s.expression[i].tolist()
        vals += s.values[i, 2:][m[2:]].tolist()
        out.append(" ".join(map(str, vals)))
    return "\n".join(out) + "\n"


def write_fap(s: FapStream, path: str | os.PathLike) -> Path:
    """Write the stream as .fap v2.1, atomically."""
    path = Path(path)
    text = format_fap(s).encode("ascii", "replace")
    atomic_write(path, lambda f: f.write(text))
    return path
