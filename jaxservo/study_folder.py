"""A study folder's saved config (``jaxservo merge``), read without JAX: the
runner is :mod:`jaxservo.study_runner`."""

from __future__ import annotations

from pathlib import Path

from jaxservo import config as cfgmod
from jaxservo import io
from jaxservo.study_config import StudyConfig


class StudyError(RuntimeError):
    """A study folder cannot be used as asked (another study's, or incomplete)."""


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
