"""Output folders: refused when they would destroy an input or a result, and written atomically.

Everything goes into a temporary folder beside the output folder, which is renamed into place
only when every file is complete; an existing output is replaced only then (with --force), so a
failed or interrupted run never leaves half a result nor destroys a good one.
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path

from margins.core.exceptions import InputError


def check_output_folder(out: Path, inputs: dict, force: bool, source: str) -> None:
    """Refuse an output folder that is an input's folder, or non-empty without --force."""
    out = Path(out).resolve()
    for role, p in inputs.items():
        p = Path(p).resolve()
        if out == p or out in p.parents:  # replacing the output folder would remove this input
            raise InputError(source, f"output folder {out} holds input '{role}' ({p}); choose another",
                             "output")
    if out.exists() and not out.is_dir():
        raise InputError(source, f"output {out} exists and is not a folder", "output")
    if out.exists() and any(out.iterdir()) and not force:
        raise InputError(source, f"output folder {out} is not empty (use {{param:force}} to replace it)", "output")
    check_writable(out, source)


def check_writable(out: Path, source: str) -> None:
    """Refuse, before any work, an output folder that cannot be made: its nearest existing
    ancestor is not a folder, or a probe folder cannot be created in it (permissions, a read-only
    file system)."""
    out = Path(os.path.abspath(out))            # not resolved: atomic_folder writes beside a symlink, not its target
    anc = out.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise InputError(source, f"cannot write the outputs to {out}: {anc} is a file, not a folder", "output")
    try:
        probe = Path(tempfile.mkdtemp(prefix=".margin-probe-", dir=anc))
    except OSError as exc:
        raise InputError(source, f"cannot write the outputs to {out}: {anc} is not writable "
                                 f"({exc.strerror or exc})", "output") from None
    probe.rmdir()


def temp_folder(out: Path) -> Path:
    return out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


@contextmanager
def atomic_folder(out: Path):
    """Yield a temporary folder; on success it replaces `out`, on any exception it is removed."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_folder(out)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # The swap: signals are held back between moving the old output aside and moving the new one
    # in, so an interruption can never leave neither in place.
    old = None
    mask = getattr(signal, "pthread_sigmask", None)          # POSIX; elsewhere the rollback remains
    blocked = mask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM}) if mask else None
    try:
        if out.exists():
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
        os.rename(tmp, out)
    except BaseException:
        if old is not None and old.exists() and not out.exists():
            os.rename(old, out)          # roll back: the good output stays in place
            old = None
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if mask:
            mask(signal.SIG_SETMASK, blocked)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
