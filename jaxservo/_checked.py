"""Derived checks remembered (private; JAX-free).

A job's preflight (``jaxservo run``'s: the inverse kinematics of its two
poses and the target in view) is a deterministic function of its inputs: the
resolved config, the contents of the files it names, this package's files,
the versions of the libraries that compute it, the XLA flags, the host device
count and the CPU. Once a preflight passed, :func:`remember` writes a record
named by a hash of all of these into ``<cache>/jaxservo_checks/`` (next to the
persistent compilation cache, :func:`jaxservo.runtime.default_cache_dir`); a
later ``--check`` or run of the same inputs finds it (:func:`passed`) and skips
the preflight, without importing JAX (docs/scale.md). A failed preflight is
never recorded, so a refusal is always computed and explained afresh; any
change of an input names another record.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

#: The first line hashed into every record's name (the record format's version).
_MAGIC = b"jaxservo-checked 1\n"
#: The distributions whose versions are part of the key (what computes a preflight).
_DISTRIBUTIONS = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "opencv-python-headless")
#: Files a config names are hashed up to this size [bytes]; a larger one makes the
#: record unkeyable (the preflight then always runs).
_MAX_NAMED_FILE = 64 << 20


@functools.cache
def package_digest() -> bytes:
    """sha256 of every file of this package (sources and assets, by relative path)."""
    root = Path(__file__).parent
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    return h.digest()


@functools.cache
def machine() -> str:
    """The CPU as far as it changes floating-point results: architecture, model
    and instruction-set flags (Linux's ``/proc/cpuinfo``; elsewhere the platform's name)."""
    info = [platform.machine(), platform.processor()]
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    first = text.split("\n\n", 1)[0]
    info += [
        ln for ln in first.splitlines() if ln.split(":")[0].strip() in ("vendor_id", "model name", "flags")
    ]
    return "\n".join(info)


@functools.cache
def _versions() -> tuple[str, ...]:
    out = []
    for d in _DISTRIBUTIONS:
        try:
            out.append(f"{d}=={version(d)}")
        except PackageNotFoundError:
            out.append(f"{d} absent")
    return tuple(out)


def _named_files(tree) -> list[list[str]]:
    """``[absolute path, sha256]`` of every string in ``tree`` (a config as plain
    data) that names an existing file, in the order found."""
    out: list[list[str]] = []

    def walk(x):
        if isinstance(x, dict):
            for v in x.values():
                walk(v)
        elif isinstance(x, list | tuple):
            for v in x:
                walk(v)
        elif isinstance(x, str) and x and len(x) < 4096:
            p = Path(x)
            try:
                if p.is_file():
                    if p.stat().st_size > _MAX_NAMED_FILE:
                        raise ValueError(f"{x}: too large to key a remembered check")
                    out.append([str(p.resolve()), hashlib.sha256(p.read_bytes()).hexdigest()])
            except OSError:
                pass

    walk(tree)
    return out


def record_path(job: str, config: dict, dtype: str, host_devices: int | None) -> Path | None:
    """Where the record of ``job``'s passed preflight on ``config`` (plain data,
    :func:`jaxservo.config.to_dict`) would be; None where it cannot be keyed."""
    from jaxservo.runtime import default_cache_dir, xla_flags

    try:
        key = {
            "job": job,
            "config": config,
            "files": _named_files(config),
            "dtype": dtype,
            "xla_flags": xla_flags(host_devices),
            "python": sys.version,
            "versions": _versions(),
            "machine": machine(),
        }
        h = hashlib.sha256(_MAGIC + package_digest())
        h.update(json.dumps(key, sort_keys=True, allow_nan=True).encode())
    except (TypeError, ValueError, OSError):
        return None
    return Path(default_cache_dir()) / "jaxservo_checks" / f"{job}-{h.hexdigest()[:40]}.json"


def passed(path: Path | None) -> bool:
    """Whether ``path`` holds a record written by :func:`remember` for its own name."""
    if path is None:
        return False
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(rec, dict) and rec.get("record") == path.stem and rec.get("passed") is True


def remember(path: Path | None) -> None:
    """Record a passed preflight at ``path`` (atomically; a failure to write is
    ignored: the next process runs the preflight again)."""
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"record": path.stem, "passed": True}) + "\n")
        tmp.replace(path)
    except OSError:
        pass
