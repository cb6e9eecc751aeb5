"""The two kinds of failure a user can cause or meet: bad input, and a computation that failed.

Every check on a file, key, column or value raises an :class:`InputError` (or a subclass) whose
message names the file, the key or column, the row where there is one, and the value. The CLI
catches these once, prints the message and exits with status 2. A :class:`ComputationError` is a
solver or fit that did not converge on valid input; the CLI exits with status 3. Anything else is
a bug in drumjax and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["ComputationError", "InputError", "choice", "read_text", "show", "rows"]


class InputError(ValueError):
    """A file, key, column or value given by the user is missing, malformed or out of range."""


class ComputationError(RuntimeError):
    """A solve or fit on valid input did not converge; the message carries the diagnostics."""


def choice(registry: dict, name, key: str):
    """The entry ``name`` of a registry of choices, or an :class:`InputError` that names the
    ``key``, lists the choices and quotes ``name``."""
    try:
        return registry[name]
    except (KeyError, TypeError):
        raise InputError(f"{key} must be one of {', '.join(registry)}; got {name!r}") from None


def read_text(path, what: str = "file") -> str:
    """The UTF-8 text of ``path``, with an :class:`InputError` naming it when it cannot be read."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{p}: is a folder, expected a {what}") from None
    except PermissionError:
        raise InputError(f"{p}: permission denied (cannot read the {what})") from None
    except UnicodeDecodeError as exc:
        line = p.read_bytes()[: exc.start].count(b"\n") + 1
        raise InputError(
            f"{p}: line {line}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset "
            f"{exc.start}); save the {what} as UTF-8"
        ) from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read the {what}: {exc.strerror}") from None


def show(value) -> str:
    """``repr`` of a value as the user wrote it: NumPy and JAX scalars as plain Python."""
    item = getattr(value, "item", None)
    if callable(item) and getattr(value, "ndim", 1) == 0:
        value = item()
    elif hasattr(value, "tolist"):
        value = value.tolist()
    return repr(value)


def rows(n: int) -> str:
    """ "1 row", "3 rows"."""
    return f"{n} row" if n == 1 else f"{n} rows"
