"""A study folder's saved config (``jaxservo merge``), read without JAX: the
runner is :mod:`jaxservo.study_runner`."""

from __future__ import annotations

import math
from pathlib import Path

from jaxservo import config as cfgmod
from jaxservo import io
from jaxservo.study_config import StudyConfig


class StudyError(RuntimeError):
    """A study folder cannot be used as asked (another study's, or incomplete)."""


def chunk_path(out: Path, k: int) -> Path:
    """The file of chunk ``k`` in the study folder ``out``."""
    return Path(out) / "chunks" / f"chunk-{k:06d}.parquet"


def n_chunks(cfg: StudyConfig) -> int:
    """The number of chunks of ``cfg`` (``chunk_size`` episodes each, the last one shorter)."""
    return math.ceil(cfg.n_episodes / cfg.chunk_size)


def finished(cfg: StudyConfig, out: str | Path) -> bool:
    """``out`` holds this very config's study with every chunk written (what a
    re-run only merges again: the config's derived checks passed when it ran)."""
    try:
        saved = load_study(out)
    except (StudyError, cfgmod.ConfigError, OSError):
        return False
    same = cfgmod.to_dict(saved) == cfgmod.to_dict(cfg)
    return same and all(chunk_path(Path(out), k).is_file() for k in range(n_chunks(cfg)))


def load_study(out: str | Path) -> StudyConfig:
    """The resolved :class:`StudyConfig` saved in the study folder ``out``
    (``out/config.yaml``), e.g. to merge or summarise it again. Raises
    :class:`StudyError` if ``out`` is not a study folder."""
    out = Path(out)
    if not out.is_dir():
        raise StudyError(f"{out}: not a folder (expected a study folder)")
    job = io.read_job(out)
    if job is not None and job.get("job") != "study":
        raise StudyError(f"{out}: holds a '{job.get('job')}' result, not a study")
    if not (out / "config.yaml").is_file() or not (out / "chunks").is_dir():
        raise StudyError(f"{out}: not a study folder (expected config.yaml and chunks/)")
    return cfgmod.load(StudyConfig, out / "config.yaml")
