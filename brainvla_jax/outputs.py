"""Atomic, exclusive outputs: every file the CLI writes goes through :func:`atomic_write`.

- A unique temporary name in the target's own directory (``.<name>.<pid>.<random>.tmp``), flushed and
  ``fsync``-ed, then ``os.replace``-d over the target (and the directory fsync-ed): a reader sees the old file
  or the new one, never half of one; a process killed mid-write leaves the old output intact.
- An advisory lock (``fcntl.flock`` on ``.<name>.lock`` beside the target): a second writer of the same output
  fails at once with a clear message instead of racing (the issue's two concurrent ``build``\\ s).
- Disk-full / read-only / permission failures become a ``ValueError`` naming the file; the temporary is
  removed and the previous output is left as it was.
- :func:`merge_json` updates a JSON sidecar (``dataset_statistics.json``) under the same lock, keeping the
  entries of other writers.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
>>> write_text(p, "hello"); p.read_text()
'hello'
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import fcntl
import json
import os
import secrets
from pathlib import Path
from typing import Iterator, Mapping

#: Locks held by this process (path -> fd), so nested writers of one output (build -> write_store) share it.
_HELD: dict[str, int] = {}
#: Directory locks held by this process (see :func:`hold_dir`).
_HELD_DIRS: dict[str, int] = {}

_OS_HINTS = {
    errno.ENOSPC: "no space left on the device; free some space or pick another output folder",
    errno.EDQUOT: "disk quota exceeded; free some space or pick another output folder",
    errno.EROFS: "the file system is read-only; pick a writable output folder",
    errno.EACCES: "permission denied; pick a writable output folder",
    errno.EPERM: "permission denied; pick a writable output folder",
}


def os_error_message(path: str | os.PathLike, e: OSError, what: str = "write") -> str:
    """One line for an OSError while writing ``path``: what failed, why, and the fix."""
    hint = _OS_HINTS.get(e.errno, e.strerror or str(e))
    return f"could not {what} {path}: {hint} ({e.strerror or e}). Any earlier version of it is left intact."


def _lock_path(path: Path) -> Path:
    return path.parent / f".{path.name}.lock"


def _acquire(path: Path, what: str) -> int | None:
    """Lock ``path`` (non-blocking); None if this process holds it already."""
    key = str(path)
    if key in _HELD:
        return None
    lp = _lock_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(os_error_message(path.parent, e, "create the folder")) from e
    while True:
        try:
            fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise ValueError(os_error_message(lp, e, "create the lock file")) from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ValueError(f"another process is writing the {what} {path} (lock {lp} is held); wait for it "
                             "to finish or pick another output path.") from None
        try:  # the file we locked must still be the one at lp (a releasing holder may have unlinked it)
            same = os.stat(lp).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    _HELD[key] = fd
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
    except OSError:
        pass  # the pid is informative only
    return fd


def _release(path: Path, fd: int) -> None:
    _HELD.pop(str(path), None)
    with contextlib.suppress(OSError):
        os.unlink(_lock_path(path))
    os.close(fd)


@contextlib.contextmanager
def exclusive(path: str | os.PathLike, what: str = "output") -> Iterator[None]:
    """Hold the advisory write lock of ``path`` (non-blocking): a second holder fails at once.

    Re-entrant within one process. The lock file is removed on release (re-checked by inode on acquire,
    so a racing remover cannot hand two processes the lock).
    """
    path = Path(os.path.abspath(os.fspath(path)))
    fd = _acquire(path, what)
    try:
        yield
    finally:
        if fd is not None:
            _release(path, fd)


def hold_dir(directory: str | os.PathLike, what: str = "run directory") -> None:
    """Lock the directory itself (its inode, no lock file) for the rest of this process: a second process
    holding it fails at once; a killed holder leaves nothing behind (the OS drops the lock with the process)."""
    d = Path(os.path.abspath(os.fspath(directory)))
    key = str(d)
    if key in _HELD_DIRS:
        return
    try:
        fd = os.open(d, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError as e:
        raise ValueError(os_error_message(d, e, "open the directory")) from e
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ValueError(f"another process is writing the {what} {d} (it holds the directory's lock); wait for it "
                         "to finish or pick another output path.") from None
    _HELD_DIRS[key] = fd


def remove_stale_locks(directory: str | os.PathLike) -> list[Path]:
    """Delete the hidden ``.<name>.lock`` files in ``directory`` that no live process holds (left by a killed
    writer; the OS released their locks already). A lock some process holds is left alone."""
    out: list[Path] = []
    d = Path(os.path.abspath(os.fspath(directory)))
    if not d.is_dir():
        return out
    for lp in sorted(d.glob(".*.lock")):
        if str(lp.parent / lp.name[1:-len(".lock")]) in _HELD:
            continue
        try:
            fd = os.open(lp, os.O_RDWR)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue  # held by a live writer
        try:  # unlink only the file we locked (a racing acquirer re-checks the inode and retries)
            if os.stat(lp).st_ino == os.fstat(fd).st_ino:
                os.unlink(lp)
                out.append(lp)
        except OSError:
            pass
        finally:
            os.close(fd)
    return out


def hold(path: str | os.PathLike, what: str = "output") -> None:
    """Take the write lock of ``path`` for the rest of this process (released by the OS when it exits):
    a training run holds its run directory so a second run into it fails at once."""
    _acquire(Path(os.path.abspath(os.fspath(path))), what)


@atexit.register
def _release_all() -> None:
    for key, fd in list(_HELD.items()):
        _release(Path(key), fd)


def _fsync_tree(p: Path) -> None:
    """fsync a written file, or every file and folder inside a written directory (a checkpoint), so that
    the rename that publishes it never points at data still in the page cache."""
    if p.is_symlink() or not p.exists():
        return
    if p.is_file():
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return
    for root, dirs, files in os.walk(p):
        for name in files:
            q = Path(root) / name
            if not q.is_symlink():
                _fsync_tree(q)
        _fsync_dir(Path(root))


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def temp_name(path: Path) -> Path:
    """A unique temporary path in ``path``'s directory (same file system, so the rename is atomic)."""
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


def is_temp_name(name: str) -> bool:
    return name.startswith(".") and name.endswith(".tmp")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, what: str = "output", lock: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is fsync-ed (a directory: every file in it) and renamed
    over ``path``.

    On any exception the temporary is removed and ``path`` is untouched; OSErrors (disk full, read-only,
    permissions) are re-raised as a ValueError naming ``path`` with the fix.
    """
    path = Path(path)
    if not lock:  # (the lock creates the folder otherwise)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(os_error_message(path.parent, e, "create the folder")) from e
    ctx = exclusive(path, what) if lock else contextlib.nullcontext()
    with ctx:
        tmp = temp_name(path)
        try:
            yield tmp
            _fsync_tree(tmp)
            os.replace(tmp, path)
            _fsync_dir(path.parent)
        except OSError as e:
            _remove(tmp)
            raise ValueError(os_error_message(path, e)) from e
        except BaseException:
            _remove(tmp)
            raise


def _remove(p: Path) -> None:
    import shutil

    with contextlib.suppress(OSError):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def write_bytes(path: str | os.PathLike, data: bytes, what: str = "output", lock: bool = True) -> Path:
    with atomic_write(path, what, lock) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str, what: str = "output", lock: bool = True) -> Path:
    return write_bytes(path, text.encode(), what, lock)


def write_json(path: str | os.PathLike, obj, what: str = "output", lock: bool = True, indent: int | None = 1) -> Path:
    return write_text(path, json.dumps(obj, indent=indent), what, lock)


def save_figure(fig, path: str | os.PathLike, what: str = "plot", lock: bool = True, **kw) -> Path:
    """``fig.savefig`` through :func:`atomic_write` (the format from ``path``'s suffix)."""
    path = Path(path)
    with atomic_write(path, what, lock) as tmp:
        fig.savefig(tmp, format=kw.pop("format", path.suffix.lstrip(".") or "png"), **kw)
    return path


def write_image(path: str | os.PathLike, image, what: str = "image", lock: bool = True, **kw) -> Path:
    """One image (``imageio.v2.imwrite``), or a list of frames (``mimsave``: GIF/MP4), written atomically.

    imageio (and ffmpeg) choose the format from the file's suffix, so the frames go to the temporary's name
    plus ``path``'s suffix, renamed onto the temporary, then published as usual."""
    import imageio.v2 as imageio

    path = Path(path)
    with atomic_write(path, what, lock) as tmp:
        inner = tmp.with_name(tmp.name + path.suffix)
        try:
            if isinstance(image, (list, tuple)):
                imageio.mimsave(inner, list(image), **kw)
            else:
                imageio.imwrite(inner, image, **kw)
            os.replace(inner, tmp)
        finally:
            _remove(inner)
    return path


def merge_json(path: str | os.PathLike, entries: Mapping, what: str = "sidecar", force: bool = False) -> dict:
    """Add/replace the top-level ``entries`` of the JSON object at ``path``, keeping every other entry.

    A file that is not a JSON object is not ours: refused (ValueError) unless ``force`` (then replaced).
    Returns the merged dict.
    """
    path = Path(path)
    with exclusive(path, what):
        cur: dict = {}
        if path.exists():
            try:
                cur = json.loads(path.read_text())
            except (ValueError, UnicodeDecodeError) as e:
                if not force:
                    raise ValueError(f"{path} exists but is not valid JSON ({e}); it would be replaced by the {what}. "
                                     "Move it away, or pass --force to replace it.") from None
                cur = {}
            if not isinstance(cur, dict):
                if not force:
                    raise ValueError(f"{path} exists but holds a JSON {type(cur).__name__}, expected an object "
                                     f"{{name: entry}}; move it away or pass --force to replace it.")
                cur = {}
        cur.update(entries)
        write_json(path, cur, what, lock=False, indent=2)
    return cur


def remove_temporaries(directory: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Delete leftover temporaries of ``name`` (None: of any output) in ``directory`` whose writer process
    is gone (``.<name>.<pid>.<random>.tmp``, files or checkpoint folders)."""
    out = []
    d = Path(directory)
    if not d.is_dir():
        return out
    for p in d.glob(f".{name}.*.tmp" if name is not None else ".*.tmp"):
        parts = p.name.split(".")
        try:
            pid = int(parts[-3])
        except (ValueError, IndexError):
            continue
        if pid != os.getpid() and not _alive(pid):
            _remove(p)
            out.append(p)
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
