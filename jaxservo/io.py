"""File output of studies, kept out of the numerical core: atomic JSON and YAML."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray) or hasattr(x, "__array__"):
        return _plain(np.asarray(x).tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


@contextlib.contextmanager
def _atomic(path: str | Path, mode: str):
    """Open a temporary file beside ``path``; rename it over ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` via a temporary file and rename (never half a file)."""
    with _atomic(path, "w") as f:
        f.write(text)
    return Path(path)


def write_json(path: str | Path, data: Any) -> Path:
    return atomic_write_text(path, json.dumps(_plain(data), indent=2) + "\n")


def write_yaml(path: str | Path, data: Any) -> Path:
    return atomic_write_text(path, yaml.safe_dump(_plain(data), sort_keys=False))


def write_npz(path: str | Path, arrays: dict) -> Path:
    """Write named arrays to ``path`` (``.npz``) atomically."""
    with _atomic(path, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
    return Path(path)


def claim_folder(out: str | Path, resolved: dict) -> bool:
    """Write ``resolved`` to ``out/config.yaml`` if there is none; return whether
    the folder's config equals ``resolved`` (so its results may be resumed)."""
    saved = Path(out) / "config.yaml"
    if not saved.exists():
        write_yaml(saved, resolved)
        return True
    return yaml.safe_load(saved.read_text()) == json.loads(json.dumps(resolved))
