"""Monte Carlo studies: configuration errors, the table's physics against
closed-form facts, and 'nothing lost, nothing repeated': the same table after a
kill and a resume, over 2 host devices and over 2 jax.distributed processes."""

from __future__ import annotations

import os
import signal
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxservo import config as cfgmod
from jaxservo.stats import wilson_interval
from jaxservo.study import METRIC_DOCS, StudyConfig
from jaxservo.study_runner import StudyError, chunk_path, merge, n_chunks, run_study
from tests import _jobs

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

ROOT = Path(__file__).resolve().parents[1]
#: The study's background jobs (tests/_jobs.py) besides the killed one.
OTHER_JOBS = ("study-arm", "study-dev2", "study-dist")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The camera study run in this process, once the background job
    ``study-killed`` has its compile in the persistent cache; the other runs are
    the background jobs ``study-*`` (tests/_jobs.py), wanted from now on."""
    killed = _jobs.get("study-killed").wait_started()
    while not list((killed.out / "chunks").glob("*.parquet")) and killed.proc.poll() is None:
        time.sleep(0.1)  # its compile is in the persistent cache from now on
    for name in OTHER_JOBS:
        _jobs.get(name)
    tmp = tmp_path_factory.mktemp("study")
    cfg = cfgmod.load(StudyConfig, killed.root / "camera.yaml")
    summary = run_study(cfg, tmp / "ref", progress=False)
    ref = pd.read_parquet(tmp / "ref" / "episodes.parquet")
    return dict(tmp=tmp, cfg=cfg, summary=summary, ref=ref)


def test_sensitivity_config_loads_and_names_bad_fields(tmp_path):
    cfg = cfgmod.load(StudyConfig, ROOT / "configs" / "sensitivity.yaml")
    assert len(cfg.conditions) == 48 and cfg.n_episodes == 3072
    bad = {
        "noise_px: [0.0, -1.0]": "noise_px[1]",
        "depth_rule: [paper, guess]": "depth_rule[1]",
        "interaction: [paper, guess]": "interaction[1]",
        "depth_source: [true]": "depth_source[0]",
        "{depth_rule: [paper], interaction: [mean]}": "interaction",
        "scenario: {noise_px: 1.0}": "scenario.noise_px",
        "poses: {roll_deg: [30.0, -30.0]}": "poses.roll_deg",
        "gain: [{l0: 0.1, linf: 0.5}]": "gain[0].l0",
        "hand_eye_deg: [90.0]": "hand_eye_deg[0]",
        "backend: gpu": "backend",
        "chunk_size: 0": "chunk_size",
        "episodes: 3": "episodes",
    }
    for text, field in bad.items():
        (tmp_path / "bad.yaml").write_text(text + "\n")
        with pytest.raises(cfgmod.ConfigError) as e, warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # the deprecated depth_rule
            cfgmod.load(StudyConfig, tmp_path / "bad.yaml")
        assert e.value.field == field, (text, str(e.value))


def test_factor_table_drives_the_conditions():
    """The grid is the product of the factor table's levels (last fastest), the
    condition arrays hold one entry per column, and the deprecated ``depth_rule``
    list is one factor whose levels are its pairs (with a FutureWarning)."""
    from jaxservo.ibvs import DEPTH_SOURCES, INTERACTION_FORMS, LEGACY_RULES
    from jaxservo.study import CONDITION_COLUMNS, FACTORS, condition_arrays

    cfg = StudyConfig(
        interaction=("current", "paper"), depth_source=("true", "estimated"), noise_px=(0.0, 1.0)
    )
    rows = cfg.conditions
    assert len(rows) == 8 and cfg.n_episodes == 8 * cfg.episodes_per_condition
    assert [(r["noise_px"], r["interaction"], r["depth_source"]) for r in rows[:4]] == [
        (0.0, "current", "true"),
        (0.0, "current", "estimated"),
        (0.0, "paper", "true"),
        (0.0, "paper", "estimated"),
    ]
    assert set(CONDITION_COLUMNS) == set(rows[0]) and {f.name for f in FACTORS} >= {
        "interaction",
        "depth_source",
    }
    arrays = condition_arrays(cfg, np.float64)
    assert set(arrays) == set(CONDITION_COLUMNS) and all(len(a) == 8 for a in arrays.values())
    assert [INTERACTION_FORMS[i] for i in np.asarray(arrays["interaction"])] == [
        r["interaction"] for r in rows
    ]
    assert [DEPTH_SOURCES[i] for i in np.asarray(arrays["depth_source"])] == [r["depth_source"] for r in rows]
    with pytest.warns(FutureWarning, match="depth_rule"):
        old = StudyConfig(depth_rule=("true", "current", "paper", "desired"))
    old.check()
    assert [(r["interaction"], r["depth_source"]) for r in old.conditions] == [
        LEGACY_RULES[r] for r in ("true", "current", "paper", "desired")
    ]


def test_wilson_interval_known_values():
    """Wilson's 95 % score interval: 5/10 -> [0.2366, 0.7634]; 0/10 -> [0, 0.2775]."""
    lo, hi = wilson_interval(np.array([5, 0, 10]), np.array([10, 10, 10]))
    np.testing.assert_allclose(lo, [0.2366, 0.0, 0.7225], atol=1e-4)
    np.testing.assert_allclose(hi, [0.7634, 0.2775, 1.0], atol=1e-4)


def test_table_columns_outputs_and_physics(study):
    """The table has one documented row per episode; the outputs exist; and the
    physics holds: exact pixels give exact depths, a 5 % error in the face's sides
    gives exactly 5 % depth error (the scale ambiguity of a known-size target),
    1 px noise a larger one, and the noise-free loops converge."""
    df, tmp, cfg = study["ref"], study["tmp"], study["cfg"]
    assert len(df) == cfg.n_episodes == 128 and list(df["episode"]) == list(range(128))
    assert set(METRIC_DOCS) <= set(df.columns)
    out = tmp / "ref"
    for f in ("config.yaml", "columns.json", "summary.csv", "summary.txt", "summary.json",
              "success_vs_noise.png", "depth_error.png", "settling_times.png"):  # fmt: skip
        assert (out / f).stat().st_size > 0, f
    assert (out / "success_vs_noise.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ok = df[df["start_ok"]]
    assert len(ok) >= 120
    exact = ok[(ok["noise_px"] == 0) & (ok["side_error"] == 0)]
    assert exact["depth_error_first"].max() < 1e-9
    scaled = ok[(ok["noise_px"] == 0) & (ok["side_error"] == 0.05)]
    np.testing.assert_allclose(scaled["depth_error_first"], 0.05, rtol=1e-7)
    noisy = ok[(ok["noise_px"] == 1) & (ok["side_error"] == 0)]
    assert noisy["depth_error_first"].median() > 1e-4
    # Poses are shared by the conditions (common random numbers).
    first = df.groupby("pose")[["offset_x_m", "initial_rotation_deg"]].nunique()
    assert (first == 1).all().all()
    # Noise-free, right model, no hand-eye error: every valid start converges.
    clean = exact[exact["hand_eye_deg"] == 0]
    assert clean["converged"].all(), clean[["episode", "final_true_pixel_error_px"]]
    assert np.isfinite(clean["settling_time_s"]).all() and (clean["settling_time_s"] > 0).all()
    # Camera backend: torque columns are null, flags false.
    assert df["peak_torque_Nm"].isna().all() and not df["joint_limit"].any()
    s = pd.read_csv(out / "summary.csv")
    assert len(s) == 16 and s["valid_starts"].sum() == len(ok)
    assert ((s["success_lo"] <= s["success_rate"]) & (s["success_rate"] <= s["success_hi"])).all()


def test_ctrl_c_then_resume_gives_the_same_table(study):
    cfg, tmp = study["cfg"], study["tmp"]
    out = tmp / "interrupted"
    done = []

    def stop_after_three(k):
        done.append(k)
        if len(done) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(cfg, out, progress=False, on_chunk=stop_after_three)
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [chunk_path(out, k).name for k in range(3)]
    with pytest.raises(StudyError, match="missing"):
        merge(cfg, out)
    again = []
    run_study(cfg, out, progress=False, on_chunk=again.append)
    assert again == list(range(3, n_chunks(cfg)))  # nothing repeated
    pd.testing.assert_frame_equal(pd.read_parquet(out / "episodes.parquet"), study["ref"], check_exact=True)


def test_kill_then_resume_gives_the_same_table(study):
    """A study process killed (SIGKILL) after it wrote two chunks resumes here from
    them (the job waits after its second chunk, so the kill is always part way)."""
    cfg, job = study["cfg"], _jobs.get("study-killed").wait_started()
    proc, out = job.proc, job.out
    deadline = time.time() + 300
    while len(list(out.glob("chunks/*.parquet"))) < 2:
        assert proc.poll() is None and time.time() < deadline, job.tail()
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    have = sorted(p.name for p in (out / "chunks").iterdir())
    assert have == [chunk_path(out, k).name for k in range(2)]  # whole files only, no temporaries
    again = []
    run_study(cfg, out, progress=False, on_chunk=again.append)
    assert again == list(range(2, n_chunks(cfg)))
    pd.testing.assert_frame_equal(pd.read_parquet(out / "episodes.parquet"), study["ref"], check_exact=True)


def test_another_study_in_the_same_folder_is_refused(study):
    other = StudyConfig(name="other", episodes_per_condition=2)
    with pytest.raises(StudyError, match="another study"):
        run_study(other, study["tmp"] / "ref", progress=False)


def test_two_host_devices_give_the_same_table(study):
    job = _jobs.get("study-dev2").wait()
    assert "2 device(s) x 1 process(es)" in job.log.read_text()
    pd.testing.assert_frame_equal(
        pd.read_parquet(job.out / "episodes.parquet"), study["ref"], check_exact=True
    )


def test_two_distributed_processes_give_the_same_table(study):
    job = _jobs.get("study-dist").wait()
    assert "1 device(s) x 2 process(es)" in job.logs[0].read_text()
    pd.testing.assert_frame_equal(
        pd.read_parquet(job.out / "episodes.parquet"), study["ref"], check_exact=True
    )


def test_arm_backend_agrees_with_the_camera_at_the_start(study):
    """The arm study (its own process) starts from the same sampled poses, reached
    by IK: its first images and depth estimates equal the free camera's, and its
    arm-only columns are filled."""
    arm = pd.read_parquet(_jobs.get("study-arm").wait().out / "episodes.parquet")
    assert len(arm) == 8 and arm["start_ok"].all()
    cam = study["ref"]
    cam = cam[
        (cam["noise_px"] == 0)
        & (cam["side_error"] == 0)
        & (cam["hand_eye_deg"] == 0)
        & (cam["interaction"] == "current")
    ]
    cam = cam.set_index("pose").loc[arm["pose"]]
    np.testing.assert_allclose(arm["initial_pixel_error_px"], cam["initial_pixel_error_px"], atol=1e-5)
    np.testing.assert_allclose(arm["initial_depth_m"], cam["initial_depth_m"], atol=1e-8)
    np.testing.assert_allclose(arm["depth_error_first"], cam["depth_error_first"], atol=1e-9)
    assert arm["peak_torque_Nm"].notna().all() and (arm["peak_torque_Nm"] > 0).all()
    assert (arm["peak_torque_fraction"] <= 1.0 + 1e-12).all()
    assert not arm["converged"].any()  # 0.2 s is too short: the flag can be false


@pytest.mark.slow
def test_shipped_sensitivity_study_end_to_end(tmp_path):
    """``jaxservo study configs/sensitivity.yaml`` (3072 episodes): the table, the
    summary and the plots; with exact pixels and true depths every start converges."""
    from jaxservo.cli import main

    assert (
        main(["study", str(ROOT / "configs" / "sensitivity.yaml"), "--out", str(tmp_path), "--no-progress"])
        == 0
    )
    df = pd.read_parquet(tmp_path / "episodes.parquet")
    assert len(df) == 3072
    s = pd.read_csv(tmp_path / "summary.csv")
    assert len(s) == 48
    exact = s[(s["noise_px"] == 0) & (~s["rounding"]) & (s["depth_source"] == "true")]
    assert (exact["success_rate"] == 1.0).all()
    for f in ("success_vs_noise.png", "depth_error.png", "settling_times.png"):
        assert (tmp_path / f).stat().st_size > 10_000
