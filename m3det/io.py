"""Atomic file writes: write to a temporary file in the same folder, fsync, then rename over the target.

A crash or a kill during a write never leaves a half-written file where a good one was. :func:`check_output_path`
tells, before any work, whether a path can be written as a file (or a folder); the writers raise
:class:`~m3det.errors.OutputError` (one line) where it cannot.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

from m3det.errors import OutputError

__all__ = ["atomic_open", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "check_output_path",
           "named_path", "read_file_list", "refuse_input", "refuse_inside", "same_path", "write_file_list"]


def _output_problem(path: Path, kind: str) -> str | None:
    """Why ``path`` cannot be written as a ``kind`` ("file" or "folder"), or None."""
    if path.exists() or path.is_symlink():
        if kind == "file" and path.is_dir():
            return "is a folder"
        if kind == "folder" and not path.is_dir():
            return "is a file"
        return None
    for parent in path.parents:  # the first existing ancestor must be a folder to create the path in
        if parent.exists():
            return None if parent.is_dir() else f"{parent} is a file, not a folder"
    return None


def named_path(option: str, path: str | Path) -> str:
    """``"--out runs/x"`` for an error message; the path alone when no option gave it."""
    return f"{option} {path}" if option else str(path)


def check_output_path(option: str, path: str | Path, kind: str) -> Path:
    """``path`` as a Path; OutputError naming ``option`` when it cannot be written as a ``kind`` ("file"/"folder")."""
    path = Path(path)
    problem = _output_problem(path, kind)
    if problem:
        raise OutputError(f"{named_path(option, path)}: {problem}; expected a {kind} path")
    return path


def same_path(a: str | Path, b: str | Path) -> bool:
    """Whether ``a`` and ``b`` name the same file or folder (symbolic links and hard links included)."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def refuse_input(option: str, path: str | Path, inputs: Iterable[tuple[str, str | Path]]) -> None:
    """OutputError when the output ``path`` of ``option`` is one of ``inputs`` (``(its option, path)`` pairs):
    writing it would replace what is being read."""
    for name, src in inputs:
        if same_path(path, src):
            raise OutputError(f"{option} {path}: the same path as {name} {src}; it would overwrite the input")


REPORT_SUFFIXES = (".json", ".md", ".png")
"""What a command's file outputs are (``--json``, ``--markdown``, ``--plot``): one of these directly in a folder read
is a report beside the inputs (a re-run replaces it), unless it is the dataset's ``clips.json``."""


def refuse_inside(option: str, path: str | Path, folders: Iterable[tuple[str, str | Path]]) -> None:
    """OutputError when the output file ``path`` of ``option`` would add a ``.txt`` file (a frame's label or
    detection file) directly to one of the ``folders`` read (``(its option, folder)`` pairs), or replace a file
    inside one, except a report (:data:`REPORT_SUFFIXES`) directly in it."""
    from m3det.data.sidecar import SIDECAR_NAME

    path = Path(path)
    for name, folder in folders:
        folder = Path(folder)
        direct = same_path(path.parent, folder)
        if direct and path.suffix == ".txt":
            raise OutputError(f"{option} {path}: a .txt file in {name} {folder}, which is read as frames")
        report = direct and path.suffix in REPORT_SUFFIXES and path.name != SIDECAR_NAME
        if path.exists() and not report and any(same_path(p, folder) for p in path.parents):
            raise OutputError(f"{option} {path}: a file inside {name} {folder}; it would overwrite an input")


@contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success it is fsynced and renamed to ``path``."""
    if mode not in ("w", "wb"):
        raise ValueError("atomic_open supports modes 'w' and 'wb'")
    path = check_output_path("", path, "file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None
    try:
        # mkstemp creates 0600 files; give the result the permissions a plain open() would (0666 & ~umask).
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.replace(tmp, path)
        except OSError as exc:  # e.g. a folder made at ``path`` while the file was written
            raise OutputError(f"{path}: cannot write ({exc.strerror or exc}); expected a file path") from None
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def atomic_write_json(path: str | Path, obj: Any, indent: int = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def write_file_list(path: str | Path, fmt: str, names: Iterable[str], key: str = "files") -> None:
    """A manifest of the files m3det wrote in a folder (``{"format": fmt, key: [sorted names]}``), atomically: what
    a later run may replace or remove there, and nothing else."""
    atomic_write_json(path, {"format": fmt, key: sorted(names)})


def read_file_list(path: str | Path, fmt: str, key: str = "files") -> list[str]:
    """The names in a :func:`write_file_list` manifest.

    Raises:
        ValueError: the file cannot be read, is not JSON, or is not a manifest of format ``fmt`` with a list of
            names under ``key`` (the reason, for the caller's message).
    """
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(str(exc)) from None
    if not isinstance(obj, dict) or obj.get("format") != fmt:
        raise ValueError(f"format is not {fmt!r}")
    names = obj.get(key)
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{key!r} is not a list of names")
    return names
