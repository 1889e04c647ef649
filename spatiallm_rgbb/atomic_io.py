"""Crash-safe writes: after a kill at any moment a path holds the complete old content or the complete new one.

Files go to a temporary sibling (same folder, so the same file system), are flushed and fsynced, then renamed over
the target with :func:`os.replace` (atomic on POSIX and Windows); the folder entry is fsynced after the rename.
Folders (an adapter: config + weights) are written into a temporary sibling folder and swapped in with one
``renameat2(RENAME_EXCHANGE)`` where Linux offers it; elsewhere with two renames, between which a kill leaves the
old content under a ``.<name>.rgbb-old-*`` sibling that :func:`recover_directory` puts back (the readers call it).

This is the pattern git uses for its refs and index (write ``*.lock``, fsync, rename).
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import IO, Any, Iterator, Optional, Union

PathLike = Union[str, os.PathLike]

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_file",
    "atomic_directory",
    "recover_directory",
]

_TMP_PREFIX = ".rgbb-tmp-"
_OLD_MARK = ".rgbb-old-"


def _fsync_dir(folder: Path) -> None:
    """fsync a folder so a rename inside it survives a power loss (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(str(folder), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _check_parent(path: Path) -> Path:
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"cannot write {str(path)!r}: its folder {str(parent)!r} does not exist")
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {str(path)!r}: it is a folder, expected a file path")
    return parent


@contextlib.contextmanager
def atomic_file(path: PathLike, mode: str = "w", encoding: Optional[str] = "utf-8") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path`` for writing; on a clean exit it replaces ``path`` atomically.

    ``mode`` is ``"w"`` (text, ``encoding``) or ``"wb"``. On an exception (or a kill) the target is untouched and
    the temporary file is removed (a kill can leave a ``.rgbb-tmp-*`` file behind, never a half-written target).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_file mode must be 'w' or 'wb', got {mode!r}")
    target = Path(path)
    parent = _check_parent(target)
    fd, tmp_name = tempfile.mkstemp(prefix=_TMP_PREFIX + target.name + ".", dir=str(parent))
    tmp = Path(tmp_name)
    try:
        if mode == "wb":
            handle: IO[Any] = os.fdopen(fd, "wb")
        else:
            handle = os.fdopen(fd, "w", encoding=encoding, newline="")
        with handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        if target.exists():
            # keep the target's permission bits (mkstemp creates 0600)
            shutil.copymode(str(target), str(tmp))
        else:
            os.chmod(str(tmp), 0o666 & ~_umask())
        os.replace(str(tmp), str(target))
        _fsync_dir(parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_file(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    with atomic_file(path, "w", encoding=encoding) as f:
        f.write(text)
    return Path(path)


def atomic_write_json(path: PathLike, obj: Any, indent: Optional[int] = 2, **dump_kwargs: Any) -> Path:
    """Serialize ``obj`` (``allow_nan=False``: NaN/inf are an error, not invalid JSON) and write it atomically."""
    dump_kwargs.setdefault("allow_nan", False)
    text = json.dumps(obj, indent=indent, **dump_kwargs) + "\n"
    return atomic_write_text(path, text)


# --- folders -------------------------------------------------------------------------------------------------

_RENAME_EXCHANGE = 2
_UNSUPPORTED = {errno.ENOSYS, errno.EINVAL, getattr(errno, "ENOTSUP", errno.EINVAL), getattr(errno, "EOPNOTSUPP", errno.EINVAL)}
_AT_FDCWD = -100


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically with Linux renameat2(RENAME_EXCHANGE); False where unsupported."""
    if not hasattr(os, "uname") or os.uname().sysname != "Linux":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    rc = fn(_AT_FDCWD, os.fsencode(str(a)), _AT_FDCWD, os.fsencode(str(b)), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in _UNSUPPORTED:
        return False
    raise OSError(err, f"renameat2 exchange of {str(a)!r} and {str(b)!r} failed: {os.strerror(err)}")


def _old_siblings(target: Path):
    prefix = "." + target.name + _OLD_MARK
    return sorted(p for p in target.parent.glob(prefix + "*") if p.is_dir())


def recover_directory(path: PathLike) -> Optional[Path]:
    """Put back a folder that a kill left mid-swap (fallback path only); returns the restored path or None.

    Only acts when ``path`` is missing and a ``.<name>.rgbb-old-*`` sibling exists (the old complete content).
    """
    target = Path(path)
    if target.exists():
        return None
    olds = _old_siblings(target)
    if not olds:
        return None
    os.rename(str(olds[-1]), str(target))
    _fsync_dir(target.parent)
    return target


def _link_or_copy_tree(src: Path, dst: Path) -> None:
    def link(s: str, d: str) -> None:
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    shutil.copytree(str(src), str(dst), copy_function=link, dirs_exist_ok=True)


@contextlib.contextmanager
def atomic_directory(path: PathLike) -> Iterator[Path]:
    """Yield an empty temporary sibling folder; on a clean exit it becomes ``path`` in one atomic step.

    Entries of an existing ``path`` that the caller did not write are carried over (hard links, so nothing is
    copied and nothing of the user's is lost). On an exception the target is untouched and the temporary folder
    removed. Readers should call :func:`recover_directory` first (only needed on systems without renameat2).
    """
    target = Path(path)
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"cannot write folder {str(target)!r}: its parent {str(parent)!r} does not exist")
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"cannot write folder {str(target)!r}: a file of that name exists")
    recover_directory(target)
    tmp = Path(tempfile.mkdtemp(prefix="." + target.name + _TMP_PREFIX, dir=str(parent)))
    try:
        yield tmp
        for f in tmp.rglob("*"):
            if f.is_file():
                with open(f, "rb") as h:
                    os.fsync(h.fileno())
        if target.exists():
            written = {p.name for p in tmp.iterdir()}
            for entry in target.iterdir():
                if entry.name in written:
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    _link_or_copy_tree(entry, tmp / entry.name)
                elif entry.is_symlink():
                    os.symlink(os.readlink(entry), tmp / entry.name)
                else:
                    try:
                        os.link(entry, tmp / entry.name)
                    except OSError:
                        shutil.copy2(entry, tmp / entry.name)
            _fsync_dir(tmp)
            if _renameat2_exchange(tmp, target):
                _fsync_dir(parent)
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                old = Path(tempfile.mkdtemp(prefix="." + target.name + _OLD_MARK, dir=str(parent)))
                os.rmdir(old)
                os.rename(str(target), str(old))
                os.rename(str(tmp), str(target))
                _fsync_dir(parent)
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(str(tmp), str(target))
            _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
