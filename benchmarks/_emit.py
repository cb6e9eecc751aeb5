"""Shared tail of the benchmark scripts: print the result as JSON and save it."""

from __future__ import annotations

import json
from pathlib import Path


def emit(result: dict, out) -> None:
    """Print ``result`` as indented JSON on stdout and write the same text to ``out``."""
    text = json.dumps(result, indent=2)
    print(text)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
