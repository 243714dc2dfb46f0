"""Small file helpers: every file the library writes appears whole or not at all."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(final_path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``final_path``; rename it into place only if the block succeeds.

    The temporary name keeps the final suffixes (``.nii.gz``, ``.mrk.json``) so writers that pick a
    format from the extension still work.
    """
    final_path = Path(final_path)
    final_path.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(final_path.suffixes)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final_path.name.split('.')[0]}-", suffix=suffix,
                                    dir=final_path.parent)
    os.close(fd)
    tmp_path = Path(tmp_name)
    try:
        yield tmp_path
        # mkstemp creates owner-only files; give the result the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, final_path)
    except OSError as error:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if error.filename is not None and Path(error.filename) == tmp_path:
            # The user asked for the final file, not for its temporary twin: name that one.
            raise OSError(error.errno, error.strerror, str(final_path)) from None
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


# Inputs of JSON are small; a larger file is refused before it is read (a pairs file of a million
# pairs is about 80 MB).
MAX_JSON_BYTES = 128 * 2 ** 20


def read_json_file(path: str | os.PathLike, what: str, max_bytes: int = MAX_JSON_BYTES):
    """A JSON file a user gave: refused in one line when it is missing, a folder, larger than
    ``max_bytes``, not UTF-8, not JSON, or nested too deeply for the parser."""
    from .errors import InputReadError

    path = Path(path)
    if path.is_dir():
        raise InputReadError(f"{what} '{path}' is a folder, not a JSON file")
    if not path.is_file():
        raise InputReadError(f"{what} '{path}' does not exist")
    size = path.stat().st_size
    if size > max_bytes:
        raise InputReadError(f"{what} '{path}' is {size / 2 ** 20:.0f} MiB; a JSON input may be at most "
                             f"{max_bytes / 2 ** 20:.0f} MiB")
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputReadError(f"{what} '{path}' is not valid JSON ({error})") from None
    except RecursionError:
        raise InputReadError(f"{what} '{path}' is nested too deeply to be JSON this program reads") from None


def write_json_atomic(path: str | os.PathLike, payload: object) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n", encoding="utf-8")


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    result = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return result == 0


def _remove_abandoned(final_dir: Path) -> None:
    """Remove the partial folders of earlier writers of ``final_dir`` that were killed (their process is gone)."""
    import shutil

    for candidate in final_dir.parent.glob(f".{final_dir.name}-*-*.partial"):
        pid_text = candidate.name[len(final_dir.name) + 2:].split("-", 1)[0]
        if not pid_text.isdigit():
            continue
        try:
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            shutil.rmtree(candidate, ignore_errors=True)
        except PermissionError:
            pass                                     # alive, someone else's


@contextlib.contextmanager
def atomic_folder(final_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield a new temporary folder beside ``final_dir``; on success it replaces ``final_dir`` whole.

    A reader sees the old folder or the new one, never a mix: the new folder is written apart and
    swapped in with one atomic exchange (where the kernel has none, with two renames, and the gap
    between them shows no folder at all, never a mixed one). On failure or interruption the
    temporary folder is removed and ``final_dir`` is untouched.
    """
    import shutil

    final_dir = Path(final_dir)
    if final_dir.exists() and not final_dir.is_dir():
        raise FileExistsError(f"'{final_dir}' exists and is not a folder")
    final_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_abandoned(final_dir)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{final_dir.name}-{os.getpid()}-", suffix=".partial",
                                    dir=final_dir.parent))
    try:
        yield tmp_dir
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_dir, 0o777 & ~umask)
        for _ in range(100):           # another writer may swap a folder in between: try again
            if final_dir.exists() and _exchange(tmp_dir, final_dir):
                shutil.rmtree(tmp_dir, ignore_errors=True)        # now the old folder
                return
            try:
                if final_dir.exists():
                    old = Path(tempfile.mkdtemp(prefix=f".{final_dir.name}-", suffix=".old", dir=final_dir.parent))
                    os.rmdir(old)
                    os.replace(final_dir, old)
                    os.replace(tmp_dir, final_dir)
                    shutil.rmtree(old, ignore_errors=True)
                else:
                    os.replace(tmp_dir, final_dir)
                return
            except OSError:
                continue
        raise OSError(f"could not replace '{final_dir}': other writers kept replacing it")
    except BaseException:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise


def sha256_file(path: str | os.PathLike, dir_fd: int | None = None) -> str:
    """The SHA-256 of a file's bytes (read relative to ``dir_fd`` when given)."""
    import hashlib

    digest = hashlib.sha256()
    fd = os.open(path, os.O_RDONLY, dir_fd=dir_fd)
    with os.fdopen(fd, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


RUN_MARKER = "run.json"
WRITTEN_BY = "catheter-rl-planner"          # the marker of a run of this program


def check_output_folder(final_dir: str | os.PathLike, marker: str = RUN_MARKER) -> Path:
    """Refuse an output folder that cannot be replaced whole: a file, or a folder of something else.

    A folder may be replaced when it is new, empty, or holds an earlier run (its ``marker``).
    Called before any work, so that a run is never refused only after it has finished.
    """
    from .errors import PlannerInputError

    final_dir = Path(final_dir)
    if final_dir.exists() and not final_dir.is_dir():
        raise PlannerInputError(f"output '{final_dir}' exists and is not a folder")
    if final_dir.is_dir() and any(final_dir.iterdir()):
        foreign = _foreign_files(final_dir, marker)
        if foreign is None:
            raise PlannerInputError(f"output '{final_dir}' is a folder that holds no earlier run of this program "
                                    f"({marker}); choose a new or empty folder (an output folder is replaced whole)")
        if foreign:
            raise PlannerInputError(f"output '{final_dir}' holds files its earlier run did not write "
                                    f"({names_text(foreign)}); move them or choose another folder (an output "
                                    "folder is replaced whole)")
    return final_dir


def names_text(names: list[str], shown: int = 3) -> str:
    """The first ``shown`` names, comma-separated, and '...' when there are more (for one-line errors)."""
    return ", ".join(names[:shown]) + (", ..." if len(names) > shown else "")


def folder_files(folder: Path) -> list[str]:
    """Every file under ``folder``, as sorted paths relative to it."""
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*") if not path.is_dir())


def _foreign_files(folder: Path, marker: str) -> list[str] | None:
    """The files in a folder that its marker does not list (None: no marker of this program)."""
    try:
        description = json.loads((folder / marker).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(description, dict) or description.get("written_by") != WRITTEN_BY \
            or not isinstance(description.get("files"), list):
        return None
    listed = set(description["files"]) | {marker}
    return [name for name in folder_files(folder) if name not in listed]


@contextlib.contextmanager
def output_folder(final_dir: str | os.PathLike, description: dict | None = None,
                  marker: str = RUN_MARKER) -> Iterator[Path]:
    """A run's output folder: written apart and swapped in whole, with ``marker`` written last.

    An interrupted run (Ctrl-C, a crash, a full disk) leaves the earlier run as it was; a finished
    one replaces it entirely, so no stale file of an earlier run survives beside the new ones.
    """
    import time

    final_dir = check_output_folder(final_dir, marker)
    with atomic_folder(final_dir) as work:
        yield work
        # The marker lists what the run wrote: the next run may replace exactly those files.
        write_json_atomic(work / marker, {**(description or {}), "written_by": WRITTEN_BY,
                                          "completed": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                          "files": folder_files(work)})


def write_together(texts: dict) -> None:
    """Write every file or none: each is written beside its final name first, and the files are
    renamed into place only when all are written (a full disk leaves the earlier files as they were)."""
    import contextlib

    with contextlib.ExitStack() as stack:
        for path, text in texts.items():
            stack.enter_context(atomic_path(path)).write_text(text, encoding="utf-8")
