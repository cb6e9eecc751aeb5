"""Execute every notebook in notebooks/ (CI): each must be stored without outputs, run without
error, and finish within the time limit. Usage: python scripts/run_notebooks.py [--timeout S]"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--timeout", type=float, default=600.0, help="per cell (s)")
    ap.add_argument("notebooks", nargs="*", help="default: notebooks/*.ipynb")
    args = ap.parse_args()
    paths = [Path(p) for p in args.notebooks] or sorted((ROOT / "notebooks").glob("*.ipynb"))
    failed = 0
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        stored = [c for c in nb.cells if c.cell_type == "code" and (c.outputs or c.execution_count)]
        if stored:
            print(f"{path.name}: stored with outputs (clear them before committing)")
            failed += 1
            continue
        t = time.perf_counter()
        try:
            NotebookClient(
                nb,
                timeout=args.timeout,
                kernel_name="python3",
                resources={"metadata": {"path": str(path.parent)}},
            ).execute()
        except Exception as exc:  # noqa: BLE001 - report any cell error and go on
            print(f"{path.name}: FAILED after {time.perf_counter() - t:.0f} s: {exc}")
            failed += 1
            continue
        print(f"{path.name}: ok in {time.perf_counter() - t:.0f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
