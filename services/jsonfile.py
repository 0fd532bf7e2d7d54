"""Reading a JSON file with errors that name the file and the problem (model tables, fish models,
path files)."""

from __future__ import annotations

import json
from pathlib import Path


def read_json(path: str | Path, error: type[Exception], what: str = ""):
    """The parsed JSON of `path`; raises `error` with "<path>: cannot read[ what] (reason)" or
    "<path>: not JSON (reason)"."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read{' ' + what if what else ''} ({exc.strerror})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not JSON (not UTF-8 text: byte {exc.start} is 0x{data[exc.start]:02x})") from None
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise error(f"{path}: not JSON ({exc if isinstance(exc, json.JSONDecodeError) else 'nested too deeply'})") from None
