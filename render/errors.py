"""The one error type of fapclone, and the native messages that must not reach the user raw.

- `FapcloneError`: bad input becomes a FapcloneError with a one-line message; the CLI prints
  `fapclone: error: <message>` on stderr and exits with status 2 for any FapcloneError.
- `short_path`: a path as it may appear in such a line (very long names shortened).
- `NativeMessages`: what native libraries (FFmpeg, libjpeg, OpenCV, Mesa) write on file
  descriptor 2 during a `with` block, captured instead of printed, so that the library can turn it
  into its own message or warning (e.g. "moov atom not found" → "not a readable video").
"""
from __future__ import annotations

import os
import re
import sys
import tempfile

#: Prefixes of native log lines dropped from messages: OpenCV's "[ WARN:0@0.08] global file.cpp:219
#: function " and FFmpeg's "[mov,mp4,m4a @ 0x5581…] ".
_NATIVE_PREFIX = re.compile(r"^\[\s*(?:WARN|ERROR|INFO|DEBUG|FATAL)[^\]]*\]\s*(?:global\s+\S+:\d+\s+\S+\s+)?"
                            r"|^\[[^\]]*@\s*0x[0-9a-fA-F]+\]\s*")


class FapcloneError(ValueError):
    """Invalid input (file, argument, array) detected by fapclone; the message is one line."""


#: Paths longer than this are shortened in messages (a 5000-character name stays one short line).
MAX_PATH_IN_MESSAGE = 120


def short_path(path) -> str:
    """`path` as text for a one-line message: at most MAX_PATH_IN_MESSAGE characters (the middle
    replaced by '…'), control characters escaped."""
    s = str(path)
    s = s.encode("unicode_escape", "backslashreplace").decode("ascii") if not s.isprintable() else s
    if len(s) > MAX_PATH_IN_MESSAGE:
        half = (MAX_PATH_IN_MESSAGE - 1) // 2
        s = f"{s[:half]}…{s[-half:]}"
    return s


class NativeMessages:
    """Capture what native code writes on file descriptor 2 inside a `with` block.

        quiet = NativeMessages()            # reusable: one temporary file for all its blocks
        with quiet:
            img = cv2.imread(path)
        if quiet.text:                      # e.g. "Premature end of JPEG file"
            warn(f"{path}: {quiet.first_line}")

    Python's own `sys.stderr` writes go to the same descriptor when sys.stderr is the real fd 2,
    so keep the blocks narrow (one native call). Nested blocks work (each restores what it found).
    When descriptor 2 is closed or cannot be duplicated, nothing is captured (text stays "").
    """

    def __init__(self):
        self._file = None
        self._saved = None
        self.text = ""

    def __enter__(self):
        self.text = ""
        try:
            if self._file is None:
                self._file = tempfile.TemporaryFile()
            self._file.seek(0)
            self._file.truncate()
            _flush_stderr()
            self._saved = os.dup(2)
            os.dup2(self._file.fileno(), 2)
        except OSError:
            self._saved = None
        return self

    def __exit__(self, *exc):
        if self._saved is None:
            return False
        _flush_stderr()
        os.dup2(self._saved, 2)
        os.close(self._saved)
        self._saved = None
        self._file.seek(0)
        self.text = self._file.read(64 * 1024).decode("utf-8", "replace")
        return False

    @property
    def first_line(self) -> str:
        """The first non-empty captured line without its logger prefix ("" when nothing)."""
        for line in self.text.splitlines():
            line = _NATIVE_PREFIX.sub("", line.strip()).strip()
            if line:
                return line[:200]
        return ""

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _flush_stderr() -> None:
    try:
        if sys.stderr is not None:
            sys.stderr.flush()
    except (OSError, ValueError):
        pass
