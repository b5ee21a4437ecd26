"""A study folder's state without JAX: what a re-run of a finished study only
merges again (the CLI then skips the config's derived checks, which passed
when it ran)."""

import dataclasses
import subprocess
import sys

from jaxservo import config as cfgmod
from jaxservo import io
from jaxservo.study_folder import chunk_path, finished, n_chunks

SENSITIVITY = "configs/sensitivity.yaml"


def _folder(tmp_path, cfg):
    out = tmp_path / "study"
    (out / "chunks").mkdir(parents=True)
    io.write_yaml(out / "config.yaml", cfgmod.to_dict(cfg))
    for k in range(n_chunks(cfg)):
        chunk_path(out, k).write_bytes(b"")
    return out


def test_finished_needs_the_same_config_and_every_chunk(tmp_path):
    from jaxservo.study_config import StudyConfig

    cfg = cfgmod.load(StudyConfig, SENSITIVITY)
    assert n_chunks(cfg) > 1
    out = _folder(tmp_path, cfg)
    assert finished(cfg, out)
    other = dataclasses.replace(cfg, seed=cfg.seed + 1)
    assert not finished(other, out)  # another config's folder
    chunk_path(out, n_chunks(cfg) - 1).unlink()
    assert not finished(cfg, out)  # half-finished: the run resumes, after its checks
    assert not finished(cfg, tmp_path / "absent")
    (out / "config.yaml").write_text("scenario: [1, 2\n")
    assert not finished(cfg, out)  # unreadable


def test_study_folder_imports_no_jax():
    code = (
        "import sys; import jaxservo.study_folder;"
        "bad = [m for m in ('jax', 'mujoco', 'cv2') if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
