"""What a path is, in words, for errors about files that must be regular (database files, model files)."""

from __future__ import annotations

import stat

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def file_kind(mode: int) -> str:
    """ "a FIFO", "a directory", ... for an `st_mode` that is not a regular file's."""
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")
