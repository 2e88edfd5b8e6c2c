"""Files the user names as outputs: never replaced unless asked, never half-written under their name.

Every command that writes a user-named file (recorder, run, recover, report's
figures) goes through :class:`Output`: the bytes go to a temporary file beside
the final name, which takes the final name by a rename only once it is
complete, so a reader never sees a partial file under it, a failed command
leaves the name as it was, and an existing file there is refused unless the
user passed ``--overwrite``.

The recorder's temporary file has a fixed name, ``NAME.part`` (see
:func:`part_path`): a recorder killed outright leaves its data there, where
``spikeloop recover NAME FIXED`` finds it.  The recorder holds a lock on it
while it writes, so a second recorder told --overwrite refuses it rather than
removing a file still being written (and the first then naming the second's
file as its recording).  Other writers use a unique hidden name, so two of
them never share a temporary file.

A write that fails (a full disk) removes the temporary file, except the
recorder's: what it holds up to then is for ``spikeloop recover``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import tempfile
from pathlib import Path
from typing import BinaryIO

PART_SUFFIX = ".part"
OVERWRITE_HELP = "replace an existing output file (default: refuse)"


class OutputError(Exception):
    """Why an output cannot be written: one line, naming the path."""


def part_path(path: Path) -> Path:
    """Where the recorder writes ``path`` until it is finished."""
    path = Path(path)
    return path.with_name(path.name + PART_SUFFIX)


def _lock(fd: int, how: int) -> bool:
    """Take a flock without waiting; False only where another open file holds it."""
    try:
        fcntl.flock(fd, how | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:  # a file system without locks: nothing to tell a running writer by
        return True
    return True


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except OSError:
        return False
    mine = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)


def _being_written(part: Path) -> bool:
    """Whether a running recorder holds ``part`` (it keeps it locked until it is finished)."""
    try:
        fd = os.open(part, os.O_RDONLY)
    except OSError:
        return False
    try:
        return not _lock(fd, fcntl.LOCK_SH)
    finally:
        os.close(fd)


def _busy(part: Path) -> OutputError:
    return OutputError(f"{part} is being written by another recorder; not replaced (give another --out, "
                       "or wait for that one to finish)")


def _folder_problem(folder: Path) -> str | None:
    # The folder may not exist yet (it is created on open): judge the nearest
    # ancestor that does, since that is where the first new entry goes.
    at = folder
    while not at.exists():
        if at.is_symlink():
            return f"{at} is a broken link"
        if at.parent == at:
            break
        at = at.parent
    if not at.is_dir():
        return f"{at} is not a folder"
    if not os.access(at, os.W_OK | os.X_OK):
        return f"cannot write into {at}: permission denied"
    # access() answers yes where creating a file still fails (a read-only or
    # special file system, root's view of /proc): try it.
    try:
        fd, probe = tempfile.mkstemp(prefix=".spikeloop-probe-", dir=at)
    except OSError as exc:
        return f"cannot write into {at}: {_why(exc)}"
    os.close(fd)
    os.unlink(probe)
    return None


def check(path: Path, overwrite: bool = False, *, part: bool = False) -> None:
    """Raise OutputError when ``path`` cannot be written as a new output.

    ``part``: the output is written through ``part_path(path)``, which must
    not hold a killed recorder's data either (nor, even with ``overwrite``, a
    running recorder's).
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path} is a directory")
    if not overwrite and (path.exists() or path.is_symlink()):
        raise OutputError(f"{path} exists; pass --overwrite to replace it")
    if part and not overwrite:
        p = part_path(path)
        if p.exists() or p.is_symlink():
            raise OutputError(
                f"{p} exists: an unfinished recording (`spikeloop recover {path} FIXED.mcap` reads it); "
                "move it away or pass --overwrite to discard it"
            )
    if part and overwrite and _being_written(part_path(path)):
        raise _busy(part_path(path))
    problem = _folder_problem(path.parent)
    if problem:
        raise OutputError(problem)


def identity(path: Path) -> tuple[int, int, int] | None:
    """What tells one version of a file from another (device, inode, mtime), or None if absent."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_mtime_ns


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


class Output:
    """One output file, written to a temporary name and renamed into place by :meth:`commit`.

    As a context manager it yields the open temporary file, commits when the
    block ends normally and discards the temporary file when it raises.
    """

    def __init__(self, path: Path, overwrite: bool = False, *, fixed_part: bool = False):
        self.path = Path(path)
        self.overwrite = overwrite
        self.fixed_part = fixed_part
        check(self.path, overwrite, part=fixed_part)
        self.tmp: Path | None = None
        self.file: BinaryIO | None = None

    def open(self) -> BinaryIO:
        folder = self.path.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if self.fixed_part:
                self.tmp = part_path(self.path)
                if self.overwrite:
                    _remove_unless_written(self.tmp)
                fd = os.open(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
                # another recorder that removed the file between its creation and this lock
                if not (_lock(fd, fcntl.LOCK_EX) and _same_file(fd, self.tmp)):
                    os.close(fd)
                    raise _busy(self.tmp)
            else:
                fd, name = tempfile.mkstemp(dir=folder, prefix=f".{self.path.name}.", suffix=PART_SUFFIX)
                self.tmp = Path(name)
                os.fchmod(fd, 0o666 & ~_umask())
        except FileExistsError:
            raise OutputError(f"{part_path(self.path)} exists: another recorder is writing {self.path}") from None
        except OSError as exc:
            raise OutputError(f"cannot write {self.path}: {_why(exc)}") from None
        self.file = os.fdopen(fd, "wb")
        return self.file

    def _close(self) -> None:
        if self.file is not None and not self.file.closed:
            # closing flushes the buffer, which fails again on a full disk; the file is closed regardless
            with contextlib.suppress(OSError):
                self.file.close()

    def commit(self) -> Path:
        """Give the finished file its name; returns that name.

        OSError where the last bytes cannot be written (the temporary file
        is removed, the recorder's kept); OutputError where it cannot be named.
        """
        assert self.tmp is not None, "commit before open"
        try:
            if self.file is not None and not self.file.closed:
                self.file.flush()
                os.fsync(self.file.fileno())
        except OSError:
            self.abandon()
            raise
        try:
            # still open, so still locked: no recorder takes the part over before it is named
            if self.fixed_part and not _same_file(self.file.fileno(), self.tmp):
                raise OutputError(f"{self.tmp} was replaced by another file while it was written; this recording is lost")
            if self.overwrite:
                os.replace(self.tmp, self.path)
            else:
                self._link_into_place()
        except OSError as exc:
            raise OutputError(f"cannot write {self.path}: {_why(exc)}; the data is in {self.tmp}") from None
        finally:
            self._close()
        return self.path

    def abandon(self) -> None:
        """After a failed write: remove the temporary file, but keep the recorder's (recover reads it)."""
        if self.fixed_part:
            self._close()
        else:
            self.discard()

    def _link_into_place(self) -> None:
        # A rename would replace a file that appeared since the check; a hard
        # link fails instead, and is as atomic.
        try:
            os.link(self.tmp, self.path)
        except FileExistsError:
            raise OutputError(
                f"{self.path} appeared while it was being written; not replaced, the data is in {self.tmp}"
            ) from None
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
                raise
            # a file system without hard links: the check just before is the best there is
            if self.path.exists() or self.path.is_symlink():
                raise OutputError(
                    f"{self.path} appeared while it was being written; not replaced, the data is in {self.tmp}"
                ) from None
            os.rename(self.tmp, self.path)
            return
        os.unlink(self.tmp)

    def discard(self) -> None:
        """Remove the temporary file: the output's name is left as it was."""
        self._close()
        if self.tmp is not None:
            try:
                os.unlink(self.tmp)
            except FileNotFoundError:
                pass

    def __enter__(self) -> BinaryIO:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


def _remove_unless_written(part: Path) -> None:
    """--overwrite: remove a killed recorder's ``part``, refusing one a running recorder holds."""
    try:
        fd = os.open(part, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        if not _lock(fd, fcntl.LOCK_EX):
            raise _busy(part)
        # unlinked, not truncated: had anything still been writing it, it would keep its own file
        if _same_file(fd, part):
            os.unlink(part)
    finally:
        os.close(fd)


def _umask() -> int:
    # mkstemp creates files 0600; outputs get the mode an ordinary open() would give
    mask = os.umask(0)
    os.umask(mask)
    return mask
