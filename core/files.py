"""Writing the user's files safely: outputs checked before any work, written atomically.

Every command that writes files checks all of its outputs first (:func:`check_outputs`): an
output that is a folder, that is one of the command's inputs, that two outputs share, or whose
folder cannot be written is refused with an :class:`~headsync.core.errors.InputError` before a
minute of work is lost or an input is overwritten. Files are then written through
:func:`atomic_output`: into a temporary file beside the target, renamed over it only when
complete, so an interrupted or failed run leaves the old file (or none), never half a file.
A symlinked output is written through: the link stays, its target gets the new content.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from headsync.core.errors import InputError


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _writable(path: Path) -> bool:
    """Whether ``path`` (a file, or a folder to create files in) may be written.

    For root, :func:`os.access` says yes to everything; a file or folder without any write
    permission bit was made read-only on purpose, and is refused for root too.
    """
    mode = os.W_OK | (os.X_OK if path.is_dir() else 0)
    if not os.access(path, mode):
        return False
    try:
        return os.geteuid() != 0 or bool(path.stat().st_mode & 0o222)
    except OSError:
        return False


def _existing_ancestor(folder: Path) -> Path:
    """``folder`` or its nearest ancestor that exists."""
    while not folder.exists() and folder.parent != folder:
        folder = folder.parent
    return folder


def check_outputs(outputs: Iterable[tuple[str, str | os.PathLike[str] | None]],
                  inputs: Iterable[str | os.PathLike[str] | None] = (), *,
                  make_folders: bool = False) -> list[Path]:
    """Refuse outputs that would fail or destroy something, before the work starts.

    Args:
        outputs: (what, path) pairs, ``what`` naming the output for the message (a flag such
            as ``--telemetry`` or ``OUT``); a pair whose path is None or empty (an optional
            output not asked for) is skipped.
        inputs: the files the command reads (None or empty entries are skipped).
        make_folders: a missing folder of an output is accepted if it can be made (its
            nearest existing parent is a writable folder); the writer makes it. Nothing is
            created here: a check that passes must leave no trace when the work then fails.

    Returns:
        The output paths given, in order.

    Raises:
        InputError: an output is a folder, is an input, is also another output, or its folder
            is missing (without ``make_folders``), not a folder or not writable, or the file
            exists and is read-only.
    """
    named = [(what, Path(path)) for what, path in outputs if path]
    ins = [Path(p) for p in inputs if p]
    for i, (what, path) in enumerate(named):
        if path.is_dir():
            raise InputError(f"{what} {path}: is a folder; give a file name")
        resolved = path.resolve()
        for source in ins:
            if resolved == source.resolve() or _same_file(path, source):
                raise InputError(f"{what} {path}: is also an input; the output must not "
                                 "overwrite it")
        for other_what, other in named[:i]:
            if resolved == other.resolve():
                raise InputError(f"{what} {path}: is also {other_what}; give each output its "
                                 "own file")
        folder = resolved.parent
        if not folder.is_dir():
            base = _existing_ancestor(folder)
            if base.exists() and not base.is_dir():
                raise InputError(f"{what} {path}: folder {folder} cannot be made: {base} is "
                                 "a file")
            if not make_folders:
                raise InputError(f"{what} {path}: folder {folder} does not exist")
            if not _writable(base):
                raise InputError(f"{what} {path}: folder {folder} cannot be made: {base} is "
                                 "not writable")
            continue
        if not _writable(folder):
            raise InputError(f"{what} {path}: folder {folder} is not writable")
        if path.exists() and not _writable(path):
            raise InputError(f"{what} {path}: file is not writable")
    return [path for _, path in named]


def check_output_folder(what: str, path: str | os.PathLike[str],
                        inputs: Iterable[str | os.PathLike[str] | None] = ()) -> Path:
    """Refuse an output *folder* that cannot be written, before the work starts.

    Args:
        what: the flag naming the folder in the message (``--out``).
        path: the folder; it may not exist yet (then its nearest existing parent must be a
            writable folder; nothing is created here).
        inputs: files or folders the command reads; the output must not be one of them.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        InputError: ``path`` is a file, is an input, or cannot be written or created.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{what} {folder}: is a file, not a folder")
    for source in (Path(p) for p in inputs if p):
        if folder.resolve() == source.resolve() or _same_file(folder, source):
            raise InputError(f"{what} {folder}: is also an input; give another folder")
    base = _existing_ancestor(folder.resolve())
    if not base.is_dir():
        raise InputError(f"{what} {folder}: cannot be made: {base} is a file")
    if not _writable(base):
        where = "folder is" if base == folder.resolve() else f"cannot be made: {base} is"
        raise InputError(f"{what} {folder}: {where} not writable")
    return folder


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], mode: str = "w", **open_args: Any
                  ) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    Args:
        path: the file to (re)place; a symlink is followed, so the link is kept. A missing
            folder is made.
        mode: ``"w"`` (text) or ``"wb"``.
        **open_args: passed to :func:`open` (``newline``, ``encoding``, ``buffering``).

    Raises:
        InputError: the temporary file cannot be created (folder missing or read-only).
        OSError: writing failed (e.g. the disk is full); the target is left as it was.
    """
    target = Path(os.path.realpath(path))
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        # 0o666 minus the umask, as an ordinary new file gets (mkstemp would make it 0600)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {exc.strerror}") from None
    try:
        with os.fdopen(fd, mode, **open_args) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        if target.exists():
            shutil.copymode(target, tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    # the rename itself is durable only once the folder is flushed; not every filesystem can
    with contextlib.suppress(OSError):
        dir_fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def write_text_atomically(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_output`."""
    with atomic_output(path) as fh:
        fh.write(text)
