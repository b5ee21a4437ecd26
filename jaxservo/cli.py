"""The ``jaxservo`` command line.

  jaxservo run [--config FILE] [--out DIR]             the arm experiment (Figs. 5-9)
  jaxservo depth-tables [--config FILE] [--out DIR]    Tables I-VIII of the paper
  jaxservo compare-opencv [--config FILE] [--out DIR]  depth solvers vs OpenCV
  jaxservo study [FILE] [--out DIR] [--host-devices N]   a Monte Carlo study (resumable)
      [--coordinator HOST:PORT --num-processes P --process-id I]   over processes
  jaxservo merge DIR                                   merge a study folder's chunks
  jaxservo tune [FILE] [--out DIR]                     tune the gains through the rollout (optax)
  jaxservo vision depth [--config FILE] [--out DIR]    Tables VII-VIII from rendered images
  jaxservo vision servo [--config FILE] [--out DIR]    an arm episode with rendered images in the loop

Each command runs its built-in default configuration when no ``--config`` is
given, prints its results, and writes them with the resolved ``config.yaml``
into the output folder it prints: ``run`` writes ``summary.json``,
``summary.txt``, ``trajectory.npz`` and the figures (PNG); the studies write
``results.json`` and ``tables.txt``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
from pathlib import Path


def _setup_jax(dtype: str, host_devices: int | None = None) -> None:
    from jaxservo.runtime import configure_jax

    configure_jax(dtype, host_devices)


def _out_dir(arg: str | None, name: str) -> Path:
    if arg:
        return Path(arg)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("results") / f"{name}-{stamp}"


def _progress(msg: str) -> None:
    print("  " + msg, file=sys.stderr, flush=True)


def _load_config(args, cls):
    from jaxservo import config as cfgmod

    try:
        cfg = cfgmod.load(cls, args.config) if args.config else cls()
        if not args.config and hasattr(cfg, "check"):
            cfg.check()
    except cfgmod.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return None
    return cfg


def _run_study(args, cls, run, fmt, name: str) -> int:
    from jaxservo import config as cfgmod
    from jaxservo import io

    cfg = _load_config(args, cls)
    if cfg is None:
        return 2
    _setup_jax(cfg.dtype)
    out = _out_dir(args.out, name)
    out.mkdir(parents=True, exist_ok=True)
    io.write_yaml(out / "config.yaml", cfgmod.to_dict(cfg))
    print(f"{name}: writing to {out}", flush=True)
    res = run(cfg, _progress)
    text = fmt(res)
    print(text)
    io.atomic_write_text(out / "tables.txt", text + "\n")
    io.write_json(out / "results.json", {"config": cfgmod.to_dict(cfg), "results": res})
    print(f"results: {out / 'results.json'}")
    return 0


def _run(args) -> int:
    from jaxservo.scenario import RunConfig

    cfg = _load_config(args, RunConfig)
    if cfg is None:
        return 2
    _setup_jax(cfg.dtype)
    import numpy as np

    from jaxservo import config as cfgmod
    from jaxservo import io, plots
    from jaxservo.scenario import format_summary, run_scenario

    out = _out_dir(args.out, "run")
    out.mkdir(parents=True, exist_ok=True)
    io.write_yaml(out / "config.yaml", cfgmod.to_dict(cfg))
    print(f"run: writing to {out}", flush=True)
    try:
        summary, main = run_scenario(cfg, _progress)
    except cfgmod.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = format_summary(summary)
    print(text)
    io.atomic_write_text(out / "summary.txt", text + "\n")
    io.write_json(out / "summary.json", {"config": cfgmod.to_dict(cfg), "summary": summary})
    io.write_npz(out / "trajectory.npz", main.history._asdict())
    uv_star = np.asarray(summary["scenario"]["uv_star_px"])
    for p in plots.arm_figures(main.history, uv_star, summary["scenario"]["image_size_px"], out):
        print(f"figure: {p}")
    print(f"summary: {out / 'summary.json'}")
    return 0


def _depth_tables(args) -> int:
    from jaxservo.paper import DepthTablesConfig, format_depth_tables, run_depth_tables

    return _run_study(args, DepthTablesConfig, run_depth_tables, format_depth_tables, "depth-tables")


def _compare_opencv(args) -> int:
    from jaxservo.compare import CompareConfig, compare_with_opencv, format_comparison

    return _run_study(args, CompareConfig, compare_with_opencv, format_comparison, "compare-opencv")


def _study(args) -> int:
    from jaxservo import config as cfgmod
    from jaxservo.study import StudyConfig

    args.config = args.file
    cfg = _load_config(args, StudyConfig)
    if cfg is None:
        return 2
    host = args.host_devices if args.host_devices > 0 else (os.cpu_count() or 1)
    _setup_jax(cfg.scenario.dtype, host)
    import jax

    if args.coordinator:
        if args.num_processes is None or args.process_id is None:
            print("error: --coordinator needs --num-processes and --process-id", file=sys.stderr)
            return 2
        jax.distributed.initialize(
            coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
        )
    from jaxservo.study_runner import StudyError, run_study

    out = Path(args.out) if args.out else Path("results") / f"study-{cfg.name}"
    print(
        f"study {cfg.name}: {cfg.n_episodes} episodes ({len(cfg.conditions)} conditions x"
        f" {cfg.episodes_per_condition}) on the {cfg.backend} backend, {len(jax.local_devices())} device(s)"
        f" x {jax.process_count()} process(es); writing to {out} (run again to resume)",
        flush=True,
    )
    try:
        summary = run_study(cfg, out, progress=not args.no_progress)
    except (StudyError, cfgmod.ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if summary is not None:
        print(summary["text"])
        for f in summary["figures"]:
            print(f"figure: {out / f}")
        print(f"episodes: {out / 'episodes.parquet'}\nsummary: {out / 'summary.csv'}")
    return 0


def _merge(args) -> int:
    from jaxservo.study_runner import StudyError, finish, load_study

    try:
        cfg = load_study(args.dir)
        _setup_jax(cfg.scenario.dtype)
        summary = finish(cfg, args.dir)
    except (StudyError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary["text"])
    return 0


def _tune(args) -> int:
    from jaxservo import config as cfgmod
    from jaxservo.tune import TuneConfig

    args.config = args.file
    cfg = _load_config(args, TuneConfig)
    if cfg is None:
        return 2
    _setup_jax(cfg.scenario.dtype)
    from jaxservo.tune_runner import TuneError, run_tune

    out = Path(args.out) if args.out else Path("results") / f"tune-{cfg.name}"
    print(
        f"tune {cfg.name}: {cfg.optimizer.name} on {cfg.train_episodes} training scenarios"
        f" ({cfg.backend} backend, {cfg.gradient}-mode gradients), {cfg.optimizer.steps} steps;"
        f" writing to {out} (run again to resume)",
        flush=True,
    )
    try:
        summary = run_tune(cfg, out, progress=not args.no_progress)
    except (TuneError, cfgmod.ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary["text"])
    for f in summary["figures"]:
        print(f"figure: {out / f}")
    print(f"tuned scenario: {out / 'tuned.yaml'}\nsummary: {out / 'summary.json'}")
    return 0


def _vision(args) -> int:
    from jaxservo import config as cfgmod
    from jaxservo.render import RenderError
    from jaxservo.vision import VisionDepthConfig, VisionServoConfig

    cls = VisionDepthConfig if args.job == "depth" else VisionServoConfig
    cfg = _load_config(args, cls)
    if cfg is None:
        return 2
    _setup_jax("float64")
    from jaxservo import vision_runner

    out = _out_dir(args.out, f"vision-{args.job}")
    print(f"vision {args.job}: writing to {out}", flush=True)
    job = vision_runner.run_depth_job if args.job == "depth" else vision_runner.run_servo_job
    try:
        res = job(cfg, out, _progress)
    except (RenderError, cfgmod.ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(res["text"])
    for f in res["figures"]:
        print(f"figure: {out / f}")
    print(f"results: {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="jaxservo", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, fn, help_ in (
        ("run", _run, "the paper's eye-in-hand arm experiment in MJX (Figs. 5-9)"),
        ("depth-tables", _depth_tables, "reproduce the paper's depth Tables I-VIII"),
        ("compare-opencv", _compare_opencv, "compare the depth solvers with OpenCV's"),
    ):
        p = sub.add_parser(name, help=help_)
        p.add_argument("--config", help="YAML config (default: the built-in one)")
        p.add_argument("--out", help="output folder (default: results/NAME-TIMESTAMP)")
        p.set_defaults(fn=fn)
    p = sub.add_parser("study", help="a Monte Carlo sensitivity study (resumes where it stopped)")
    p.add_argument("file", nargs="?", help="YAML StudyConfig (default: the built-in one)")
    p.add_argument("--out", help="study folder (default: results/study-NAME; the same folder resumes)")
    p.add_argument(
        "--host-devices",
        type=int,
        default=0,
        help="CPU devices to shard the episodes over (default 0: one per core)",
    )
    p.add_argument("--coordinator", help="jax.distributed coordinator HOST:PORT (multi-process runs)")
    p.add_argument("--num-processes", type=int, help="number of processes (with --coordinator)")
    p.add_argument("--process-id", type=int, help="this process's index (with --coordinator)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=_study)
    p = sub.add_parser("tune", help="tune the gains by gradient descent through the rollout (resumes)")
    p.add_argument("file", nargs="?", help="YAML TuneConfig (default: the built-in one)")
    p.add_argument("--out", help="output folder (default: results/tune-NAME; the same folder resumes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=_tune)
    p = sub.add_parser("vision", help="rendered images and OpenCV vertex detection in the loop")
    p.add_argument(
        "job",
        choices=("depth", "servo"),
        help="depth: Tables VII-VIII from images; servo: a closed-loop episode",
    )
    p.add_argument("--config", help="YAML VisionDepthConfig or VisionServoConfig (default: the built-in one)")
    p.add_argument("--out", help="output folder (default: results/vision-JOB-TIMESTAMP)")
    p.set_defaults(fn=_vision)
    p = sub.add_parser("merge", help="merge and summarise a study folder's chunks")
    p.add_argument("dir", help="the study folder")
    p.set_defaults(fn=_merge)
    args = parser.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
