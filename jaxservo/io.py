"""File output, kept out of the numerical core: atomic files, result folders and
their ownership, provenance and progress.

A result folder is claimed by one job: ``job.json`` names the job, its state
(``running`` until everything it promises is written, then ``complete``: it is
written last) and the versions that made it. A folder is used only if it is
new, empty, or a folder of the same job (a resumable job resumes it if its
``config.yaml`` equals the new one); a folder holding files jaxservo did not
write is refused unless ``force``. A job that fails or is interrupted before it
wrote any result leaves nothing behind (see :func:`job_folder`).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

#: The file that says which job owns a folder and whether it finished.
JOB_FILE = "job.json"
#: Files a job writes before it has results (removed if it stops without any).
_CLAIM_FILES = (JOB_FILE, "config.yaml")


class FolderError(ValueError):
    """An output folder cannot be used: a file, under a file, not writable, or
    holding files of another job or of the user. The message is one line."""


def plain_data(x: Any) -> Any:
    """JSON-able data. Non-finite floats: ``+inf`` -> ``"inf"`` (e.g. a settling
    time of an episode that never settled), ``-inf`` -> ``"-inf"``, NaN (not a
    number: no data) -> ``null``."""
    if isinstance(x, dict):
        return {str(k): plain_data(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain_data(v) for v in x]
    if hasattr(x, "__array__"):  # NumPy and JAX arrays, NumPy scalars
        import numpy as np

        return plain_data(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def _file_mode() -> int:
    """The mode a new file gets from ``open()`` under this process's umask."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[Any]:
    """Open a temporary file beside ``path`` (``mode`` "w" or "wb"); rename it over
    ``path`` when the block ends without error, else remove it: a reader never
    sees half a file. The file gets the usual mode (0666 less the umask)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, mode) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove_partial_files(folder: str | Path) -> int:
    """Remove the temporary files :func:`atomic_open` leaves when a process is
    killed mid-write (``NAME.<random>.tmp``) in ``folder`` and its subfolders; returns
    how many."""
    n = 0
    for p in Path(folder).rglob("*.tmp"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` via a temporary file and rename (never half a file)."""
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def write_json(path: str | Path, data: Any) -> Path:
    return atomic_write_text(path, json.dumps(plain_data(data), indent=2, allow_nan=False) + "\n")


def write_yaml(path: str | Path, data: Any) -> Path:
    return atomic_write_text(path, yaml.safe_dump(plain_data(data), sort_keys=False))


def write_npz(path: str | Path, arrays: dict) -> Path:
    """Write named arrays to ``path`` (``.npz``) atomically."""
    import numpy as np

    with atomic_open(path, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
    return Path(path)


def provenance() -> dict:
    """What made a result: package versions, the date (UTC), the devices."""
    from importlib.metadata import PackageNotFoundError, version

    def ver(name: str) -> str | None:
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    out = {
        "versions": {n: ver(n) for n in ("jaxservo", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy")},
        "python": sys.version.split()[0],
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if "jax" in sys.modules:
        import jax

        out["devices"] = {"platform": jax.default_backend(), "local": jax.local_device_count()}
        out["devices"]["processes"] = jax.process_count()
    return out


# --------------------------------------------------------------------------- folders


def read_job(out: str | Path) -> dict | None:
    """The folder's ``job.json`` (None if it has none or it is unreadable)."""
    try:
        data = json.loads((Path(out) / JOB_FILE).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _first_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _writable(folder: Path) -> bool:
    """Whether a file can be created in ``folder``: tried, then removed and the
    folder's times restored (the permission bits do not tell for root)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    st = folder.stat()
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".jaxservo-probe-")
    except OSError:
        return False
    os.close(fd)
    os.unlink(tmp)
    with contextlib.suppress(OSError):
        os.utime(folder, ns=(st.st_atime_ns, st.st_mtime_ns))
    return True


def check_folder(out: str | Path, job: str, *, resumable: bool = False, force: bool = False) -> str:
    """Check that ``out`` can take the results of ``job``, writing nothing.

    Returns ``"new"`` (absent or empty), ``"resume"`` (a folder of the same
    resumable job; its ``config.yaml`` is compared by :func:`claim_folder`) or
    ``"replace"`` (an unfinished folder of the same job, or ``force``). Raises
    :class:`FolderError` if ``out`` is a file, lies under a file, cannot be
    written, holds a finished non-resumable result (unless ``force``) or files
    jaxservo did not write (unless ``force``).
    """
    out = Path(out)
    name = str(out)
    if out.exists() and not out.is_dir():
        raise FolderError(f"--out {name}: is a file, not a folder")
    base = _first_existing(out)
    if not base.is_dir():
        raise FolderError(f"--out {name}: lies under {base}, which is a file, not a folder")
    if not _writable(base):
        raise FolderError(f"--out {name}: {base} is not writable")
    if not out.exists():
        return "new"
    entries = sorted(p.name for p in out.iterdir())
    if not entries:
        return "new"
    owner = read_job(out)
    if owner is None and resumable and "config.yaml" in entries:
        owner = {"job": job, "state": "running"}  # a folder of an earlier jaxservo version
    if owner is not None and owner.get("job") == job:
        if resumable:
            return "resume"
        if owner.get("state") == "complete" and not force:
            raise FolderError(
                f"--out {name}: holds a finished '{job}' result; choose another folder or pass --force"
            )
        return "replace"
    if force:
        return "replace"
    what = f"a '{owner['job']}' result" if owner is not None else "files jaxservo did not write"
    shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
    raise FolderError(f"--out {name}: holds {what} ({shown}); choose an empty or new folder, or pass --force")


def _write_job(out: Path, job: str, state: str, **extra) -> None:
    write_json(out / JOB_FILE, {"job": job, "state": state, **extra, **provenance()})


def claim_folder(out: str | Path, resolved: dict, job: str | None = None) -> bool:
    """Write ``resolved`` to ``out/config.yaml`` if there is none (and, with
    ``job``, a ``job.json`` saying the job is running); return whether the
    folder's config equals ``resolved`` (so its results may be resumed)."""
    out = Path(out)
    saved = out / "config.yaml"
    if job is not None and read_job(out) is None:
        out.mkdir(parents=True, exist_ok=True)
        _write_job(out, job, "running")
    if not saved.exists():
        write_yaml(saved, resolved)
        return True
    return same_config(saved, resolved)


def same_config(saved: str | Path, resolved: dict) -> bool:
    """Whether the YAML file ``saved`` is absent or holds ``resolved``."""
    saved = Path(saved)
    if not saved.exists():
        return True
    try:
        return yaml.safe_load(saved.read_text()) == json.loads(json.dumps(plain_data(resolved)))
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return False


def resume_folder(out: str | Path, job: str, resolved: dict, *, claim: bool, what: str) -> None:
    """Check (``claim=False``: writing nothing) or claim ``out`` for the resumable
    ``job`` with config ``resolved``: new, empty, or this config's own folder
    (claiming then removes the ``*.tmp`` a killed run left). Raises
    :class:`FolderError`; ``what`` names the other run in the message
    (``"the results of another study"``)."""
    out = Path(out)
    check_folder(out, job, resumable=True)
    same = claim_folder(out, resolved, job) if claim else same_config(out / "config.yaml", resolved)
    if not same:
        raise FolderError(f"--out {out}: holds {what} ({out / 'config.yaml'} differs); choose another folder")
    if claim:
        remove_partial_files(out)


def _has_results(out: Path) -> bool:
    """Whether ``out`` holds anything besides the claim files, empty folders and
    temporary files (a write that was cut short)."""
    for p in out.rglob("*"):
        if p.is_file() and p.suffix != ".tmp" and not (p.parent == out and p.name in _CLAIM_FILES):
            return True
    return False


@contextlib.contextmanager
def job_folder(
    out: str | Path, job: str, resolved: dict, *, resumable: bool = False, force: bool = False
) -> Iterator[Path]:
    """Claim ``out`` for ``job`` (see :func:`check_folder`), yield it, and mark it
    complete when the block ends without error (``job.json`` is written last).

    If the block raises (an error or Ctrl-C) before any result file is written,
    the claim is undone: the files and folders this call created are removed, so
    a corrected re-run is not refused. Results already written stay (a
    resumable job resumes from them; ``job.json`` says ``running``).
    """
    out = Path(out)
    check_folder(out, job, resumable=resumable, force=force)
    created = []  # the folders this call creates, outermost first
    p = out
    while not p.exists():
        created.insert(0, p)
        p = p.parent
    before = {q.name for q in out.iterdir()} if out.is_dir() else set()
    t0 = time.time()
    try:  # everything from the first folder made on, so an interrupt anywhere is undone
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise FolderError(f"--out {out}: cannot create it ({e.strerror or e})") from None
        if resumable:
            resume_folder(out, job, resolved, claim=True, what=f"a '{job}' run of another config")
        else:
            _write_job(out, job, "running")
            write_yaml(out / "config.yaml", resolved)
        yield out
    except BaseException:
        if out.is_dir() and not _has_results(out):
            for name in _CLAIM_FILES:
                if name not in before:
                    (out / name).unlink(missing_ok=True)
            if not before:
                remove_partial_files(out)
            for d in reversed(created):
                with contextlib.suppress(OSError):
                    if d.is_dir() and not any(d.rglob("*")):
                        shutil.rmtree(d)
        raise
    mark_complete(out, job, seconds=round(time.time() - t0, 3))


def mark_complete(out: str | Path, job: str, **extra) -> None:
    """Write ``out/job.json`` saying ``job`` finished (the last file a job writes)."""
    _write_job(Path(out), job, "complete", **extra)


def folder_was_kept(out: str | Path) -> bool:
    """Whether ``out`` exists and holds results (after an interrupted job)."""
    out = Path(out)
    return out.is_dir() and _has_results(out)


# --------------------------------------------------------------------------- progress


class LineProgress:
    """A progress display for a log file or pipe: one line per update (tqdm's
    carriage returns would join every update into one line there)."""

    def __init__(self, total: int, desc: str, unit: str, initial: int = 0, stream=None):
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()

    def update(self, n: int = 1) -> None:
        self.n += n
        dt = time.perf_counter() - self.t0
        pct = 100.0 * self.n / self.total if self.total else 100.0
        print(f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct:.0f} %, {dt:.1f} s)", file=self.stream)
        self.stream.flush()

    def set_postfix_str(self, text: str) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def close(self) -> None:
        pass


def progress_bar(total: int, desc: str, *, unit: str = "it", initial: int = 0, enabled: bool = True):
    """A tqdm bar on a terminal, :class:`LineProgress` lines when stderr is not a
    terminal, a silent tqdm when ``enabled`` is False."""
    from tqdm import tqdm

    if enabled and not sys.stderr.isatty():
        return LineProgress(total, desc, unit, initial)
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not enabled, smoothing=0.1)


def announce(msg: str) -> None:
    """One line on stderr (what a long step is doing)."""
    print("  " + msg, file=sys.stderr, flush=True)
