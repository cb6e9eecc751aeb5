"""One output-folder rule for every verb: refuse, lock, stage, then move drumjax's own files in.

- A non-empty ``--out`` is refused unless ``force``. With ``force`` drumjax replaces only the
  files its manifest (``.drumjax-manifest.json``) lists, and refuses to write over any other.
- All checks (a file in the way, an unwritable parent, another run holding the lock) happen when
  the folder is opened, before any computation.
- Results are written to a staging folder beside ``--out`` and moved in only when the verb
  succeeds; a failure or a signal removes the staging folder and leaves ``--out`` as it was.
- Folders are made with the umask's permissions. Staging folders left by a killed run are
  removed (and said so) by the next run into the same folder.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import sys
from pathlib import Path

from . import interrupts
from .errors import InputError

__all__ = ["MANIFEST", "OutputFolder"]

MANIFEST = ".drumjax-manifest.json"
_STAGING_MARK = ".drumjax-staging"


def _version() -> str:
    from . import __version__

    return __version__


class OutputFolder:
    """The ``--out`` folder of one verb run; use as ``with OutputFolder(out, verb) as folder:``.

    Write results into ``folder.staging`` (a :class:`~pathlib.Path`); they are moved into ``out``
    when the ``with`` block ends without an exception.
    """

    def __init__(self, out, verb: str, force: bool = False, names=(), quiet: bool = False):
        self.out = Path(out)
        self.verb = verb
        self.force = force
        self.names = tuple(names)
        self.quiet = quiet
        self.staging: Path | None = None
        self._lock_fd: int | None = None
        self._lock_path = self.out.parent / f".{self.out.name}.drumjax-lock"

    # -- checks ---------------------------------------------------------------------------
    def _manifest(self) -> set[str]:
        p = self.out / MANIFEST
        if not p.is_file():
            return set()
        try:
            files = json.loads(p.read_text())["files"]
        except (OSError, ValueError, KeyError, TypeError):
            raise InputError(
                f"{p}: unreadable drumjax manifest; remove it by hand, or choose another --out"
            ) from None
        return {str(f) for f in files}

    def _user_files_in_the_way(self, names) -> list[str]:
        ours = self._manifest()
        clash = [n for n in names if n not in ours and (self.out / n).exists()]
        for n in names:
            if n in ours and (self.out / n).is_dir():
                clash += [f"{n}/{f}" for f in foreign_files(self.out / n)]
        return sorted(clash)

    def check(self) -> None:
        """Raise :class:`InputError` if this run could not write its results into ``out``."""
        out = self.out
        if out.exists() and not out.is_dir():
            raise InputError(f"--out {out}: exists and is not a folder")
        parent = out.parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise InputError(f"--out {out}: {parent} is not a folder")
        target = out if out.exists() else parent
        if not os.access(target, os.W_OK | os.X_OK):
            raise InputError(f"--out {out}: {target} is not writable (permission denied)")
        if out.exists() and not os.access(out.parent, os.W_OK | os.X_OK):
            raise InputError(f"--out {out}: {out.parent} is not writable (permission denied)")
        if out.exists() and any(out.iterdir()):
            if not self.force:
                raise InputError(
                    f"--out {out}: folder exists and is not empty; use --force to replace the "
                    "files drumjax wrote there (nothing else is touched)"
                )
            clash = self._user_files_in_the_way(self.names)
            if clash:
                raise InputError(
                    f"--out {out}: would overwrite {', '.join(clash)}, which drumjax did not "
                    "write; move them or choose another --out"
                )

    # -- lock and staging -----------------------------------------------------------------
    def _lock(self) -> None:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                with contextlib.suppress(OSError):
                    who = os.read(fd, 64).decode().strip()
                os.close(fd)
                raise InputError(
                    f"--out {self.out}: another drumjax run (pid {who or '?'}) is writing "
                    "there; wait for it to finish or choose another --out"
                ) from None
            # The holder we waited on may have removed the file: lock the one on disk.
            try:
                same = os.fstat(fd).st_ino == os.stat(self._lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def _unlock(self) -> None:
        if self._lock_fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self._lock_path)
        os.close(self._lock_fd)
        self._lock_fd = None

    def _remove_stale(self) -> None:
        for p in self.out.parent.glob(f".{self.out.name}.drumjax-tmp-*"):
            if (p / _STAGING_MARK).exists():
                shutil.rmtree(p, ignore_errors=True)
                self._say(f"removed {p}, partial output of an earlier run that was killed")
        for p in self.out.parent.glob(f".{self.out.name}.tmp-*"):
            self._say(f"note: {p} looks like partial output of an older drumjax; not touched")

    def _say(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def _cleanup(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None
        self._unlock()

    def __enter__(self) -> OutputFolder:
        self.check()
        self._lock()
        try:
            interrupts.register(self._cleanup)
            self._remove_stale()
            self.check()  # again, now that no other run can change it
            staging = self.out.parent / f".{self.out.name}.drumjax-tmp-{os.getpid()}"
            shutil.rmtree(staging, ignore_errors=True)
            os.mkdir(staging)  # the umask's permissions, unlike mkdtemp's 0700
            (staging / _STAGING_MARK).touch()
            self.staging = staging
        except BaseException:
            interrupts.unregister(self._cleanup)
            self._cleanup()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                with interrupts.commit_section():
                    self._commit()
        finally:
            interrupts.unregister(self._cleanup)
            self._cleanup()

    # -- commit ---------------------------------------------------------------------------
    def _commit(self) -> None:
        staging = self.staging
        (staging / _STAGING_MARK).unlink()
        new = sorted(p.name for p in staging.iterdir())
        manifest = {"drumjax_version": _version(), "verb": self.verb, "files": new}
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        if not self.out.exists():
            os.replace(staging, self.out)
            self.staging = None
            return
        clash = self._user_files_in_the_way(new)
        if clash:
            raise InputError(
                f"--out {self.out}: would overwrite {', '.join(clash)}, which drumjax did not "
                "write; results not written"
            )
        old = self._manifest()
        for name in new:
            if (self.out / name).is_dir():
                _remove_ours(self.out / name)
            os.replace(staging / name, self.out / name)
        for name in sorted(old - set(new) - {MANIFEST}):
            if (self.out / name).is_dir():
                _remove_ours(self.out / name)
                continue
            with contextlib.suppress(FileNotFoundError):
                (self.out / name).unlink()
        os.replace(staging / MANIFEST, self.out / MANIFEST)


def write_manifest(folder, verb: str) -> None:
    """List a results folder's files (and sub-folders) in its manifest, so that a later run
    with ``--force`` may replace them and nothing else."""
    folder = Path(folder)
    files = sorted(p.name for p in folder.iterdir() if p.name != MANIFEST)
    manifest = {"drumjax_version": _version(), "verb": verb, "files": files}
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")


def foreign_files(folder) -> list[str]:
    """Entries of a drumjax results folder that its manifest does not list (recursively, as
    paths relative to it): files a user put there."""
    folder = Path(folder)
    p = folder / MANIFEST
    try:
        ours = set(json.loads(p.read_text())["files"])
    except (OSError, ValueError, KeyError, TypeError):
        ours = set()
    out = []
    for entry in sorted(folder.iterdir()):
        if entry.name == MANIFEST:
            continue
        if entry.name not in ours:
            out.append(entry.name)
        elif entry.is_dir():
            out += [f"{entry.name}/{f}" for f in foreign_files(entry)]
    return out


def _remove_ours(folder: Path) -> None:
    """Remove a sub-folder drumjax wrote, after checking that it holds nothing else."""
    foreign = foreign_files(folder)
    if foreign:
        raise InputError(
            f"{folder}: holds {', '.join(foreign)}, which drumjax did not write; results not "
            "written"
        )
    shutil.rmtree(folder)
