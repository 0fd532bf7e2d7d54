"""Reading a JSON file with errors that name the file and the problem (model tables, fish models,
path files)."""

from __future__ import annotations

import json
from pathlib import Path


def read_json(path: str | Path, error: type[Exception], what: str = ""):
    """The parsed JSON of `path`; raises `error` with "<path>: cannot read[ what] (reason)" or
    "<path>: not JSON (reason)"."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise error(f"{path}: cannot read{' ' + what if what else ''} ({exc.strerror})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not JSON ({exc})") from None
