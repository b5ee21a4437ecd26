"""The ``jaxservo`` command line.

  jaxservo run [--config FILE] [--out DIR]             the arm experiment (Figs. 5-9)
  jaxservo depth-tables [--config FILE] [--out DIR]    Tables I-VIII of the paper
  jaxservo compare-opencv [--config FILE] [--out DIR]  depth solvers vs OpenCV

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

#: Set before JAX initialises its CPU backend (DEVELOPERS.md: ~100x faster MJX batches).
XLA_CPU_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def _setup_jax(dtype: str) -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + XLA_CPU_FLAGS).strip()
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    cache = os.environ.get("JAXSERVO_JAX_CACHE", os.path.expanduser("~/.cache/jaxservo/jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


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
    args = parser.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
