"""Output folders that never hold a half-written or untrusted file.

- :func:`check_out_dir` — an ``--out`` that is a file, or a folder that cannot be created or
  written, is refused (:class:`OutputError`) before any work is done (``create=False``: the
  folder is only checked, made when the first file is written).
- :func:`atomic_path` / :func:`write_text` — every output file is written to a temporary name
  in its folder and renamed over the target (``os.replace`` is atomic on one filesystem), so
  a reader sees the old file or the new one, never an empty or truncated one.
- :func:`write_manifest` / :func:`verify_manifest` — ``manifest.json`` is written last into a
  result folder: the byte size and SHA-256 of each file, plus whatever the writer adds (the
  input hash).  A folder whose manifest is missing, unreadable or contradicted by a file is
  not a result.
- :class:`FolderLock` — one writer per folder: an exclusive ``flock`` on ``.tiltmpc.lock``
  (the kernel drops it when its process dies, so a lock left by a dead process is no lock);
  the holder's pid, host and start time are written into the file for the refusal message.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import time
from pathlib import Path

from tiltmpc.errors import OutputError

MANIFEST = "manifest.json"
LOCK_NAME = ".tiltmpc.lock"


def check_out_dir(path: str | Path, what: str = "--out", create: bool = True) -> Path:
    """Refuse (:class:`OutputError`) an output folder that is a file or cannot be written.

    An existing folder is proved writable by a probe file; a missing one by its nearest
    existing ancestor (a folder we may write into), and created when ``create``."""
    p = Path(path)
    try:
        if p.exists() and not p.is_dir():
            raise OutputError(f"{what} {str(p)!r} is a file, not a folder: give a folder to write into")
        if p.is_dir():
            fd, probe = _mkstemp(p / ".write-probe")
            os.close(fd)
            os.unlink(probe)
        else:
            _check_ancestor(p)
            if create:
                p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise OutputError(f"{what} {str(p)!r} cannot be written ({reason}): choose a writable folder") from None
    return p


def _check_ancestor(p: Path) -> None:
    """The nearest existing ancestor of a missing folder must be a folder we may write into."""
    import errno

    a = p.absolute().parent
    while not a.exists():
        a = a.parent
    if not a.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(a))
    if not os.access(a, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(a))


def _mkstemp(target: Path) -> tuple[int, Path]:
    """A new private file beside ``target`` (same folder, so a rename is atomic)."""
    for k in range(100):
        tmp = target.with_name(f".{target.name}.{os.getpid()}.{time.monotonic_ns() % 10**9}.{k}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644), tmp
        except FileExistsError:
            continue
    raise OutputError(f"cannot create a temporary file beside {str(target)!r}")


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; on success it replaces ``path``, else it is removed."""
    target = Path(path)
    fd, tmp = _mkstemp(target)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_text(path: str | Path, text: str) -> None:
    """Atomically replace ``path`` with ``text`` (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def remove_stale_temporaries(folder: str | Path) -> None:
    """Temporary files an interrupted writer left in ``folder``."""
    for f in Path(folder).glob(".*.tmp"):
        with contextlib.suppress(OSError):
            f.unlink()


# ------------------------------------------------------------------------------------------
# completion manifest
# ------------------------------------------------------------------------------------------
def file_digest(path: str | Path) -> dict:
    h = hashlib.sha256()
    n = 0
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
            n += len(block)
    return {"bytes": n, "sha256": h.hexdigest()}


def write_manifest(folder: str | Path, files, **extra) -> dict:
    """Write ``folder/manifest.json`` last: digests of ``files`` (names in ``folder``) + ``extra``."""
    folder = Path(folder)
    m = {"files": {name: file_digest(folder / name) for name in sorted(files)}, **extra}
    write_text(folder / MANIFEST, json.dumps(m, indent=1, sort_keys=True, default=_plain) + "\n")
    return m


def _plain(x):
    """numpy scalars and the like as JSON values."""
    return x.item() if hasattr(x, "item") else str(x)


def verify_manifest(folder: str | Path) -> dict | None:
    """The manifest of ``folder`` if it parses and every file it lists is intact, else None."""
    folder = Path(folder)
    try:
        m = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
        files = m["files"]
        for name, want in files.items():
            if file_digest(folder / name) != want:
                return None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return m


def drop_manifest(folder: str | Path) -> None:
    """Declare ``folder`` incomplete (before its files are rewritten)."""
    with contextlib.suppress(FileNotFoundError):
        (Path(folder) / MANIFEST).unlink()


# ------------------------------------------------------------------------------------------
# one writer per folder
# ------------------------------------------------------------------------------------------
class FolderLock:
    """Exclusive lock of an output folder held for a ``with`` block (non-blocking: refuses)."""

    def __init__(self, folder: str | Path, what: str = "tiltmpc batch", remove: bool = False):
        self.path = Path(folder) / LOCK_NAME
        self.what = what
        self.remove = remove     # unlink the lock file on release (a solve's folder keeps only its results)
        self.fd: int | None = None

    def __enter__(self) -> "FolderLock":
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 4096).decode("utf-8", "replace").strip() or "another process"
            os.close(fd)
            raise OutputError(f"{str(self.path.parent)!r} is in use by another {self.what} ({holder}); "
                              "wait for it to finish or choose another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}, started "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self.fd, 0)
                if self.remove:          # unlinked while still held: a newcomer makes its own file
                    self.path.unlink()
            os.close(self.fd)     # closing the last descriptor releases the flock
            self.fd = None
