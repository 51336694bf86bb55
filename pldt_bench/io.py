"""Safe file I/O at the edges: atomic writes, one text reader, disk faults as one line, locks.

Atomic writes go to a temp file in the same folder, fsynced, then renamed over the target: a
reader sees the old file or the new one, never half of one; a crash leaves at most a
``.<name>.tmp-<pid>`` file behind, which no reader opens.

Every text file a user can hand us (catalogues, cards, suites, JSON side files) is read through
:func:`read_text`, so that bytes that are not UTF-8 become the one-line error naming the file.
A full disk, a read-only folder or a name too long is turned into the same kind of one-line
error by :func:`disk_error` (the CLI also does this for any such error it did not foresee).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import socket
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pldt_bench.errors import BenchError, DataError
from pldt_bench.paths import home

# errno → what to do about it (the folder is named in front; "{elsewhere}": see _elsewhere).
_DISK_FIXES = {
    errno.ENOSPC: "the disk is full: free space there or {elsewhere}",
    errno.EDQUOT: "the disk quota is used up: free space there or {elsewhere}",
    errno.EROFS: "the file system is read-only: {elsewhere}",
    errno.EACCES: "permission denied: make it writable or {elsewhere}",
    errno.EPERM: "operation not permitted: make it writable or {elsewhere}",
    errno.ENAMETOOLONG: "a file name is too long: use shorter ids or a shorter path",
}


def _elsewhere(where: str | Path | None, option: str | None = None) -> str:
    """How to write somewhere else: through PLDT_BENCH_HOME for a path under it (the caches,
    the runs), TMPDIR for a temporary folder, and the command's own output option for a path
    the user chose (its --help names it: --out, --results, --run-dir, --runs-dir...), or the
    ``option`` that named the path, where the caller knows it."""
    if option is not None:
        return f"give {option} a path on a writable disk"
    if where is not None:
        try:
            path = Path(where).resolve()
            if path.is_relative_to(home().resolve()):
                return "point PLDT_BENCH_HOME at a writable folder"
            temporary = path.is_relative_to(Path(tempfile.gettempdir()).resolve())
        except (OSError, RuntimeError, ValueError):
            temporary = False
        return (
            "give the command a writable folder with its output option (--out, --results, "
            "--run-dir or --runs-dir: see its --help)"
            + (", or point TMPDIR at one for its temporary files" if temporary else "")
        )
    return "point PLDT_BENCH_HOME at a writable folder"


def disk_error(
    exc: OSError, folder: str | Path | None = None, option: str | None = None
) -> BenchError | None:
    """The one-line error for a disk fault (full, read-only, no permission, name too long), or
    None when `exc` is another kind of OSError; ``option``: the command-line option that named
    the path (the fix names it)."""
    if exc.errno not in _DISK_FIXES:
        return None
    where = folder if folder is not None else (exc.filename or None)
    fix = _DISK_FIXES[exc.errno].format(elsewhere=_elsewhere(where, option))
    shown = str(where) if where is not None else "a folder"
    if len(shown) > 160:  # ENAMETOOLONG: the name itself is the problem; do not print it all
        shown = shown[:80] + "…" + shown[-40:]
    return BenchError(f"cannot write {shown}: {fix}")


def disk_error_any(exc: BaseException, folder: str | Path | None = None) -> BenchError | None:
    """:func:`disk_error` also for libraries that wrap the OS error in another exception
    (h5py raises ValueError/RuntimeError whose text carries "errno = 28")."""
    if isinstance(exc, OSError) and exc.errno is not None:
        return disk_error(exc, folder)
    text = str(exc)
    for code in _DISK_FIXES:
        if f"errno = {code}," in text or os.strerror(code) in text:
            return disk_error(OSError(code, os.strerror(code)), folder)
    return None


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (creating parent folders).

    On any failure (a full disk: ENOSPC) the temp file is removed and the original error is
    raised, not an error of the clean-up; the target keeps its old content."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is None:  # a write or fsync on a full disk names no file: name the target
            exc.filename = str(path)
        raise
    finally:
        with contextlib.suppress(OSError):  # never hide the real error behind the clean-up's
            tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def read_text(path: str | Path, *, error: type[BenchError] = DataError, fix: str = "") -> str:
    """The UTF-8 text of a file; a file that is not UTF-8 (or cannot be read) is one line."""
    path = Path(path)
    fix = fix or "fix or restore the file"
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: no such file; check the path") from None
    except IsADirectoryError:
        raise error(f"{path} is a folder, not a file; check the path") from None
    except OSError as exc:
        raise error(f"{path} cannot be read ({exc.strerror or exc}); {fix}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise error(f"{path}: line {line} is not valid UTF-8 text; {fix}") from None


def read_json(path: str | Path, *, error: type[BenchError] = DataError, fix: str = "") -> Any:
    """A JSON file's value; undecodable bytes or bad syntax are one line naming the file."""
    text = read_text(path, error=error, fix=fix)
    try:
        return json.loads(text)
    except ValueError as exc:  # JSONDecodeError; also RecursionError-free for our files
        raise error(
            f"{path} is not valid JSON ({exc}); {fix or 'fix or restore the file'}"
        ) from None


def read_json_object(
    path: str | Path, *, error: type[BenchError] = DataError, fix: str = ""
) -> dict[str, Any]:
    """:func:`read_json` for files that must hold one JSON object."""
    value = read_json(path, error=error, fix=fix)
    if not isinstance(value, dict):
        raise error(f"{path} does not hold a JSON object; {fix or 'fix or restore the file'}")
    return value


def sha256_file(path: str | Path) -> str:
    """``"sha256:<hex>"`` of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    """``"sha256:<hex>"`` of bytes."""
    return "sha256:" + hashlib.sha256(data).hexdigest()


def file_in_the_way(path: Path) -> Path | None:
    """The path itself or the nearest existing folder above it, when that is not a folder."""
    for p in (path, *path.parents):
        if p.exists():
            return None if p.is_dir() else p
    return None


def check_writable(
    folder: str | Path, what: str = "output", *, keep: bool = True, option: str | None = None
) -> Path:
    """Create `folder` if needed and prove it takes a file (cheap: one empty temp file), so a
    read-only or full home is refused before any expensive work starts. ``keep=False``: remove
    again the folders this made (a check that fails later leaves no empty folder behind; the
    caller makes the folder when it writes). ``option``: the command-line option that named
    it, for the error's fix."""
    folder = Path(folder)
    probe = folder / f".write-test-{os.getpid()}"
    made: list[Path] = []  # the folders this call created, deepest first
    try:
        for p in reversed([p for p in (folder, *folder.parents) if not p.exists()]):
            try:
                p.mkdir()
                made.insert(0, p)
            except FileExistsError:  # another process made it meanwhile: not ours to remove
                pass
        try:
            with open(probe, "wb") as f:
                f.write(b"x")
                f.flush()
                os.fsync(f.fileno())
        finally:
            probe.unlink(missing_ok=True)  # a full disk leaves it created but empty
            if not keep:
                for p in made:
                    with contextlib.suppress(OSError):  # only if empty: another process may
                        p.rmdir()  # have written into it meanwhile
    except OSError as exc:
        err = disk_error(exc, folder, option)
        if err is None:
            raise BenchError(
                f"cannot write the {what} folder {folder} ({exc}); choose another"
            ) from None
        raise err from None
    return folder


def check_free_space(folder: str | Path, need_bytes: int, what: str) -> None:
    """Refuse up front when `folder`'s disk has less free space than `need_bytes`."""
    folder = Path(folder)
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:  # pragma: no cover - nothing to measure: the write itself will say
        return
    if free < need_bytes:
        raise BenchError(
            f"cannot write {folder}: {what} needs about {need_bytes / 2**20:.0f} MiB but the disk "
            f"has {free / 2**20:.0f} MiB free; free space there or point PLDT_BENCH_HOME elsewhere"
        )


def jsonable(x: Any) -> Any:
    """`x` with mappings, sequences, arrays and scalars (numpy, 0-d torch) made JSON-native."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist") and callable(x.tolist):  # numpy arrays and scalars, torch tensors
        return x.tolist()
    return x


# ---------------------------------------------------------------------------- locks
class LockHeld(BenchError):
    """Another live process holds the lock (its pid and host are in the message)."""

    def __init__(self, message: str, owner: str) -> None:
        super().__init__(message)
        self.owner = owner


def _owner_text() -> str:
    return f"pid {os.getpid()} on {socket.gethostname()}"


@contextlib.contextmanager
def file_lock(path: str | Path, what: str, *, wait: bool = False) -> Iterator[Path]:
    """Hold an exclusive ``fcntl.flock`` on `path` (created, recording pid + host; removed on
    release, so no lock file stays behind).

    The kernel drops a flock when its process dies, so a lock left by a killed process (kill -9)
    is simply taken over: its file still names the dead pid, and the next holder overwrites it.
    Without `wait`, a lock another live process holds raises :class:`LockHeld` naming it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            try:
                owner = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
            except OSError:
                owner = ""
            os.close(fd)
            owner = owner or "another process"
            raise LockHeld(
                f"{what} is in use by {owner} ({path}); wait for it to finish", owner
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:  # the holder before us may have removed the file: then lock the new one
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, (_owner_text() + "\n").encode(), 0)
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()  # still holding the lock: a waiter then re-checks the inode
        os.close(fd)  # releases the flock
