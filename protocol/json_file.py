"""Strict reading of a user's JSON file: every failure is one sentence naming the file.

Devices are refused (``/dev/zero`` would be read until memory runs out; a pipe such as
``/dev/stdin`` is fine), a key given twice is refused (JSON would keep the last value
silently), and the decoder's own limits (nesting depth, digits of an integer) are
reported as what they are instead of as internal errors.
"""

from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path
from typing import Any

__all__ = ["DuplicateKeyError", "JsonFileError", "read_json_file", "unique_keys"]


class JsonFileError(ValueError):
    """A JSON file that cannot be read or decoded (the message names the file)."""


class DuplicateKeyError(ValueError):
    """A JSON object gives the same key twice."""

    def __init__(self, key: Any) -> None:
        super().__init__(f"the key {key!r} is given twice in one object")
        self.key = key


def unique_keys(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    """``object_pairs_hook`` of :mod:`json` and msgpack that refuses repeated keys.

    Raises
    ------
    DuplicateKeyError
        On the first key given twice in one object.
    """
    doc: dict[Any, Any] = {}
    for key, value in pairs:
        if key in doc:
            raise DuplicateKeyError(key)
        doc[key] = value
    return doc


def read_json_file(path: str | os.PathLike[str], what: str = "file",
                   max_bytes: int | None = None) -> Any:
    """The decoded content of the JSON file ``path``.

    Parameters
    ----------
    path : str or path-like
        The file.
    what : str
        What the file is, for the messages (``"--update file"``).
    max_bytes : int, optional
        Largest size read: a file larger than any of its kind is refused before it is
        decoded (``/proc`` files report a size of 0, so the size is checked on reading).

    Returns
    -------
    Any
        The decoded document.

    Raises
    ------
    JsonFileError
        When the file is a device or a directory, cannot be read, is not UTF-8 or not
        JSON, nests too deeply, holds an integer of more than 4300 digits, repeats a key,
        or is larger than ``max_bytes``.
    """
    name = str(path)
    try:
        mode = Path(path).stat().st_mode
        if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
            raise JsonFileError(f"{what} {name!r} is a device, not a JSON file")
        if stat.S_ISDIR(mode):
            raise JsonFileError(f"{what} {name!r} is a directory, not a JSON file")
        with open(path, "rb") as fh:
            data = fh.read() if max_bytes is None else fh.read(max_bytes + 1)
    except OSError as exc:  # also EIO from /proc/self/mem, or no permission
        raise JsonFileError(f"cannot read {what} {name!r}: {exc.strerror or exc}") from None
    if max_bytes is not None and len(data) > max_bytes:
        raise JsonFileError(f"{what} {name!r} is larger than {max_bytes} bytes: not a "
                            f"{what} file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise JsonFileError(f"{what} {name!r} is not UTF-8 text (byte {data[exc.start]:#04x} "
                            f"at offset {exc.start})") from None
    try:
        return json.loads(text, object_pairs_hook=unique_keys)
    except json.JSONDecodeError as exc:
        raise JsonFileError(f"{what} {name!r} is not JSON: {exc}") from None
    except DuplicateKeyError as exc:
        raise JsonFileError(f"{what} {name!r}: {exc}") from None
    except RecursionError:
        raise JsonFileError(f"{what} {name!r} nests arrays or objects too deeply") from None
    except ValueError:  # int() of a literal beyond Python's limit of digits
        raise JsonFileError(f"{what} {name!r} holds an integer of more than "
                            f"{sys.get_int_max_str_digits()} digits") from None
