"""Files and signals from an untrusted world: checks before reading, atomic writes, interrupts at safe points.

* Reads: :func:`regular_file` refuses what is not a regular file (directories, devices, FIFOs, sockets) and what is
  too large, before anything is opened; :func:`check_zip` refuses archives whose members would expand beyond a
  limit (zip bombs), are too many, or have names that climb out of the archive.
* Writes: :func:`check_output` refuses a target that exists and is not a regular file, and finds out whether the
  target's folder can be created and written, without creating anything; :func:`atomic_path` creates the folder
  only when the output is written, writes under a temporary name, applies the user's umask, flushes to disk and
  renames; on any error or interrupt (``KeyboardInterrupt``, and ``SIGTERM`` through :func:`interrupts_at_safe_points`)
  the temporary file is removed and an existing output is left as it was.
* Interrupts: the command line runs under :func:`interrupts_at_safe_points`, which turns SIGINT and SIGTERM into a
  flag; long loops call :func:`check_interrupt` between chunks, which raises in the main thread there (an
  interrupt delivered inside a library callback could otherwise be swallowed). A second signal raises at once.
"""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import stat
import tempfile
import tokenize
import zipfile
from pathlib import Path

from .errors import ArtifactError, InputError

MAX_FILE_BYTES = 1 << 30  #: largest file hjverify reads (1 GiB)
MAX_NAME, MAX_PATH = 255, 4000  #: bytes in a file name and in a path (the usual file system limits)
TEMP_EXTRA = 16  #: what an atomic write's temporary name adds to the file's name
MAX_EXPANDED_BYTES = 4 << 30  #: largest total an archive may expand to
MAX_RATIO = 200  #: largest compression ratio of a large archive member (a zip bomb is far above)
LARGE_MEMBER = 256 << 20  #: members expanding beyond this must not exceed MAX_RATIO (smaller ones: only the total)
MAX_MEMBERS = 10_000


def host_memory() -> int:
    """Bytes of memory available on this machine now (MemAvailable; else the physical memory)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def check_memory(need: float, what: str, fix: str, param: str | None = None, error=None) -> None:
    """Refuse (``error``, default InputError) when ``need`` bytes exceed what this machine has available, with
    both figures and ``fix``."""
    avail = host_memory()
    if need > avail:
        raise (error or InputError)(f"{what} needs about {_size(need)} of memory but {_size(avail)} is available; "
                                    f"{fix}", param=param)


def _size(n: float) -> str:
    for unit, k in (("TiB", 40), ("GiB", 30), ("MiB", 20)):
        if n >= 1 << k:
            return f"{n / 2**k:.1f} {unit}"
    return f"{n / 1024:.0f} KiB"


def regular_file(path, what: str, param: str | None = None, max_bytes: int = MAX_FILE_BYTES,
                 error=ArtifactError) -> Path:
    """``path`` as a Path if it is an existing regular file of at most ``max_bytes``, else ``error``."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{what} {str(path)!r} does not exist", param=param) from None
    except OSError as exc:
        raise error(f"{what} {str(path)!r} cannot be read ({exc.strerror})", param=param) from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode)
                or stat.S_ISBLK(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else "not a regular file")
        raise error(f"{what} {str(path)!r} is {kind}; give a regular file", param=param)
    if st.st_size == 0:  # also what /proc and /sys report for files whose reads can block or never end
        raise error(f"{what} {str(path)!r} is empty (or a pseudo-file reporting no size); give a regular file",
                    param=param)
    if st.st_size > max_bytes:
        raise error(f"{what} {str(path)!r} is {st.st_size / 2**20:.0f} MiB, more than the {max_bytes / 2**20:.0f} MiB "
                    "hjverify reads", param=param)
    if not os.access(path, os.R_OK):
        raise error(f"{what} {str(path)!r} is not readable", param=param)
    return path


def check_zip(path, what: str, param: str | None = None, max_total: int = MAX_EXPANDED_BYTES,
              max_ratio: float = MAX_RATIO, max_members: int = MAX_MEMBERS, error=ArtifactError) -> list[str]:
    """Member names of the zip archive at ``path`` after checking its size, ratio and names (no member read)."""
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, RuntimeError) as exc:
        raise error(f"{path}: not a readable archive ({_why(exc)})", param=param) from None
    if len(infos) > max_members:
        raise error(f"{path}: {len(infos)} members in the archive, more than {max_members}", param=param)
    total = 0
    for info in infos:
        name = info.filename
        if info.flag_bits & 0x1:
            raise error(f"{path}: archive member {name!r} is encrypted", param=param)
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise error(f"{path}: archive member {name!r} uses compression method {info.compress_type}; only stored "
                        "and deflated members are read", param=param)
        if name.startswith("/") or ".." in Path(name).parts or "\\" in name:
            raise error(f"{path}: archive member name {name!r} leaves the archive", param=param)
        total += info.file_size
        if info.compress_size and info.file_size / info.compress_size > max_ratio and info.file_size > LARGE_MEMBER:
            raise error(f"{path}: archive member {name!r} expands {info.file_size / info.compress_size:.0f}-fold "
                        f"(limit {max_ratio}); refused as a possible zip bomb", param=param)
    if total > max_total:
        raise error(f"{path}: the archive expands to {total / 2**30:.1f} GiB, more than {max_total / 2**30:.0f} GiB",
                    param=param)
    return [i.filename for i in infos]


def check_npz(path, what: str, param: str | None = None, error=ArtifactError) -> list[str]:
    """:func:`check_zip`, then every member must be a ``.npy`` array whose header fits its size (headers only)."""
    names = check_zip(path, what, param, error=error)
    try:
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    raise error(f"{path}: not an hjverify {what} file (member {info.filename!r} is not an array)",
                                param=param)
                with z.open(info) as f:
                    check_npy_header(f, info.file_size, f"{path}: member {info.filename!r}", param, error)
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, NotImplementedError) as exc:
        raise error(f"{path}: not a readable archive ({_why(exc)})", param=param) from None
    return names


def _why(exc: BaseException) -> str:
    """An exception's first line, short (its type where it has no message)."""
    return next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:120]


def check_npy_header(f, available: int, what: str, param: str | None = None, error=ArtifactError) -> None:
    """Read the ``.npy`` header from the open binary file ``f`` and check that the array it declares is a plain
    (not object) array that fits in the ``available`` bytes after the header: so a crafted header cannot make a
    reader allocate more than the file holds."""
    import numpy as np
    from numpy.lib import format as npy

    start = f.tell()
    try:
        version = npy.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = npy.read_array_header_1_0(f, max_header_size=10_000)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = npy.read_array_header_2_0(f, max_header_size=10_000)
        else:
            raise ValueError(f"npy version {version}")
    except (ValueError, OSError, EOFError, SyntaxError, tokenize.TokenError, zipfile.BadZipFile) as exc:
        raise error(f"{what}: not a readable .npy array ({_why(exc)})", param=param) from None
    if dtype.hasobject:
        raise error(f"{what}: holds Python objects (a pickle); refused unread", param=param)
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if need > available - (f.tell() - start):
        raise error(f"{what}: its header declares {need:,} bytes of data, more than the file holds", param=param)


def check_output(path, param: str = "out") -> Path:
    """``path`` as a Path if hjverify may write a file there: it does not exist or is a regular file, and its
    folder exists and is writable or can be created. Creates nothing."""
    path = Path(path)
    for part in path.parts:
        n, limit = len(os.fsencode(part)), MAX_NAME - (TEMP_EXTRA if part == path.name else 0)
        if n > limit:
            short = part if len(part) <= 40 else part[:37] + "..."
            raise InputError(f"output path part {short!r} is too long ({n} bytes; a file name may have at most "
                             f"{limit} here): choose a shorter name", param=param)
    if len(os.fsencode(str(path))) > MAX_PATH:
        raise InputError(f"output path is longer than {MAX_PATH} bytes; choose a shorter one", param=param)
    if path.exists() or path.is_symlink():
        try:
            st = os.stat(path)
        except OSError as exc:
            raise InputError(f"output path {str(path)!r} cannot be used ({exc.strerror})", param=param) from None
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"output path {str(path)!r} is a directory; give a file name", param=param)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"output path {str(path)!r} exists and is not a regular file (a device or FIFO); "
                             "choose another output path", param=param)
    folder = path.parent if str(path.parent) else Path(".")
    existing = folder
    while not existing.exists():
        if existing.is_symlink() or existing == existing.parent:
            break
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise InputError(f"cannot create output folder {str(folder)!r}: {str(existing)!r} is a file; choose another "
                         "output path", param=param)
    if not existing.exists() or not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"output folder {str(folder)!r} cannot be created or written; choose another output path",
                         param=param)
    if existing == folder:  # the only reliable test (root ignores permission bits; some file systems refuse)
        try:
            fd, probe = tempfile.mkstemp(prefix=".hjverify-probe.", dir=folder)
            os.close(fd)
            os.unlink(probe)
        except OSError as exc:
            raise InputError(f"output folder {str(folder)!r} is not writable ({exc.strerror}); choose another output "
                             "path", param=param) from None
    return path


def fresh_output(path, force: bool, param: str = "out") -> Path:
    """``path`` if hjverify may write there and it does not exist yet (or ``force`` says to replace it)."""
    path = check_output(path, param=param)
    if path.exists() and not force:
        raise InputError(f"{str(path)!r} already exists; pass --force to replace it, or choose another path",
                         param=param)
    return path


def fresh_folder(folder, marker: str, force: bool, param: str) -> Path:
    """An output folder whose earlier result (any file matching ``marker``) is replaced only with ``force``."""
    folder = Path(folder)
    if folder.is_dir() and any(folder.glob(marker)) and not force:
        raise InputError(f"{str(folder)!r} already holds a result ({marker}); pass --force to replace it, or choose "
                         "another folder", param=param)
    return folder


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path, interruptible: bool = True):
    """Yield a temporary path next to ``path``; on success give it the umask's permissions and rename it to
    ``path``, on any error or interrupt remove it (``path`` is then left as it was). ``interruptible=False``:
    a SIGINT/SIGTERM that arrived meanwhile does not stop the rename (a result worth keeping, such as a
    finished run); the caller's next :func:`check_interrupt` raises it."""
    path = Path(path)
    check_output(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InputError(f"cannot write {str(path)!r}: {exc.strerror}", param="out") from None
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        if interruptible:
            check_interrupt()  # an interrupt during the write: keep the old output
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO):
            raise InputError(f"cannot write {str(path)!r}: {exc.strerror}; nothing was written", param="out") from None
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------------------------------------
# Interrupts

class Terminated(BaseException):
    """Raised at a safe point after SIGTERM (like KeyboardInterrupt for SIGINT)."""


_pending: list[int] = []


def check_interrupt() -> None:
    """Raise ``KeyboardInterrupt`` (SIGINT) or :class:`Terminated` (SIGTERM) if one arrived (cheap otherwise)."""
    if _pending:
        sig = _pending.pop()
        _pending.clear()
        raise Terminated() if sig == signal.SIGTERM else KeyboardInterrupt()


@contextlib.contextmanager
def interrupts_at_safe_points():
    """Within: SIGINT and SIGTERM set a flag that :func:`check_interrupt` turns into an exception in the main
    thread; a second signal before that raises immediately. For entry points (the command line)."""
    def handler(signum, frame):
        if _pending:
            _pending.clear()
            raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
        _pending.append(signum)

    import threading

    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _pending.clear()
