"""jaxservo: image-based visual servoing with depths from a known object model,
simulated in JAX and MJX (a free camera and a 6-DOF eye-in-hand arm).

  jaxservo run            the paper's arm experiment (Figs. 5-9)
  jaxservo depth-tables   the paper's depth Tables I-VIII
  jaxservo compare-opencv the depth solvers against OpenCV's
  jaxservo study          a Monte Carlo sensitivity study (resumable)
  jaxservo merge DIR      merge and summarise a study folder's chunks
  jaxservo tune           tune the gains through the rollout with optax (resumable)
  jaxservo vision depth|servo   rendered images and OpenCV vertex detection in the loop
  jaxservo calibrate      camera and hand-eye calibration from rendered ChArUco views

Every job takes ``--config FILE`` (default: its built-in configuration),
``--out DIR``, ``--force`` (write into a folder that holds other files) and
``--check`` (validate the config and the folder, run nothing). A job prints
its results and writes them, with the resolved ``config.yaml`` and ``job.json``
(written last: ``complete`` once every output is there), into the folder it
prints. Bad input exits with status 2 and one line naming the file and field;
Ctrl-C exits with 130 and says what was kept.
"""

from __future__ import annotations

import _thread
import argparse
import atexit
import contextlib
import dataclasses
import datetime
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxservo")
    except PackageNotFoundError:
        return "unknown"


def _err(msg: str) -> None:
    print(f"jaxservo: error: {msg}", file=sys.stderr, flush=True)


def _progress(msg: str) -> None:
    print("  " + msg, file=sys.stderr, flush=True)


@dataclasses.dataclass(frozen=True)
class _Job:
    """One command: its config type, how to check and run it, where it writes.

    ``run(cfg, out, args) -> dict`` returns ``text`` (printed), ``figures``
    (file names) and ``files`` (the main result files, printed last)."""

    name: str
    config: type
    run: Callable[[Any, Path, argparse.Namespace], dict]
    dtype: Callable[[Any], str] = lambda cfg: "float64"
    # The derived checks (JAX and MuJoCo): None for none. Once passed, remembered
    # for the same inputs (jaxservo._checked) and skipped, JAX-free.
    preflight: Callable[[Any], None] | None = None
    # Work a run can start beside its preflight (in a thread; its errors are
    # ignored, the run does the work itself then): None for none.
    prepare: Callable[[Any], None] | None = None
    # True: ``out`` already holds this config's finished result, whose derived
    # checks passed when it ran (the preflight is skipped: a re-merge is fast).
    finished: Callable[[Any, Path], bool] = lambda cfg, out: False
    resumable: bool = False
    default_out: Callable[[Any], str] | None = None  # None: NAME-TIMESTAMP


# --------------------------------------------------------------------------- preflight


def _scenario_reachable(rc, prefix: str = "") -> None:
    """Build the scenario once (inverse kinematics of both poses, the target in
    view) so an unreachable pose is reported before anything is written."""
    from jaxservo.config import ConfigError
    from jaxservo.scenario import build_scenario

    try:
        build_scenario(rc)
    except ConfigError as e:
        raise e.under(prefix) from None


def _start_prepare(job: _Job, cfg) -> None:
    """``job.prepare(cfg)`` in a daemon thread (a refusal's exit does not wait for it)."""
    import threading

    def go():
        try:
            job.prepare(cfg)
        except Exception:  # noqa: BLE001, S110 (the run does the same work itself)
            pass

    threading.Thread(target=go, name=f"jaxservo-{job.name}-prepare", daemon=True).start()


def _prepare_run(rc) -> None:
    from jaxservo.scenario import prepare_run

    prepare_run(rc)


# --------------------------------------------------------------------------- jobs


def _run_tables(run, fmt):
    def go(cfg, out: Path, args) -> dict:
        from jaxservo import config as cfgmod
        from jaxservo import io

        res = run(cfg, _progress)
        text = fmt(res)
        io.atomic_write_text(out / "tables.txt", text + "\n")
        io.write_json(
            out / "results.json", {"config": cfgmod.to_dict(cfg), "results": res, **io.provenance()}
        )
        return {"text": text, "figures": [], "files": {"results": out / "results.json"}}

    return go


def _depth_tables(cfg, out, args):
    from jaxservo.paper import format_depth_tables, run_depth_tables

    return _run_tables(run_depth_tables, format_depth_tables)(cfg, out, args)


def _compare(cfg, out, args):
    from jaxservo.compare import compare_with_opencv, format_comparison

    return _run_tables(compare_with_opencv, format_comparison)(cfg, out, args)


def _run_arm(cfg, out: Path, args) -> dict:
    import threading

    import numpy as np

    from jaxservo import config as cfgmod
    from jaxservo import io, plots
    from jaxservo.scenario import format_summary, run_scenario

    # matplotlib loads while the rollout computes (figures need its results).
    figures_ready = threading.Thread(target=plots.preload, name="jaxservo-plots", daemon=True)
    figures_ready.start()
    summary, main = run_scenario(cfg, _progress)
    text = format_summary(summary)
    io.atomic_write_text(out / "summary.txt", text + "\n")
    io.write_npz(out / "trajectory.npz", main.history._asdict())
    uv_star = np.asarray(summary["scenario"]["uv_star_px"])
    figures_ready.join()
    figures = plots.arm_figures(main.history, uv_star, summary["scenario"]["image_size_px"], out)
    # summary.json after the figures: a folder with it has every output.
    io.write_json(
        out / "summary.json", {"config": cfgmod.to_dict(cfg), "summary": summary, **io.provenance()}
    )
    return {
        "text": text,
        "figures": [p.name for p in figures],
        "files": {"summary": out / "summary.json"},
    }


def _study(cfg, out: Path, args) -> dict:
    import jax

    from jaxservo.study_runner import run_study

    if cfg.design is not None:
        d = cfg.design
        what = f"a {d.method} design of {len(d.factors.bounds())} factors, {d.samples} samples"
    else:
        what = f"{len(cfg.conditions)} conditions x {cfg.episodes_per_condition}"
    print(
        f"study {cfg.name}: {cfg.n_episodes} episodes ({what}) on the {cfg.backend} backend,"
        f" {len(jax.local_devices())} device(s) x {jax.process_count()} process(es)",
        flush=True,
    )
    summary = run_study(cfg, out, progress=not args.no_progress)
    if summary is None:  # not process 0
        return {"text": "", "figures": [], "files": {}}
    table = "indices" if cfg.design is not None else "summary"
    return {
        "text": summary["text"],
        "figures": summary["figures"],
        "files": {"episodes": out / "episodes.parquet", table: out / f"{table}.csv"},
    }


def _tune(cfg, out: Path, args) -> dict:
    from jaxservo.tune_runner import run_tune

    print(
        f"tune {cfg.name}: {cfg.optimizer.name} on {cfg.train_episodes} training scenarios"
        f" ({cfg.backend} backend, {cfg.gradient}-mode gradients), {cfg.optimizer.steps} steps",
        flush=True,
    )
    summary = run_tune(cfg, out, progress=not args.no_progress)
    return {
        "text": summary["text"],
        "figures": summary["figures"],
        "files": {"tuned scenario": out / "tuned.yaml", "summary": out / "summary.json"},
    }


def _vision(cfg, out: Path, args) -> dict:
    from jaxservo import vision_runner

    job = vision_runner.run_depth_job if args.job == "depth" else vision_runner.run_servo_job
    res = job(cfg, out, _progress)
    return {"text": res["text"], "figures": res["figures"], "files": {"results": out}}


def _calibrate(cfg, out: Path, args) -> dict:
    from jaxservo import config as cfgmod
    from jaxservo import io
    from jaxservo.calibrate import format_calibration, run_calibration

    res = run_calibration(cfg, _progress)
    text = format_calibration(res)
    io.atomic_write_text(out / "calibration.txt", text + "\n")
    io.write_yaml(out / "calibration.yaml", {"config": cfgmod.to_dict(cfg), **res, **io.provenance()})
    return {"text": text, "figures": [], "files": {"calibration": out / "calibration.yaml"}}


def _nested_scenario_reachable(cfg) -> None:
    _scenario_reachable(cfg.scenario, "scenario.")


def _study_finished(cfg, out: Path) -> bool:
    from jaxservo.study_folder import finished

    return finished(cfg, out)


def _resumable(name: str, config: type, run) -> _Job:
    """A job over ``config.scenario`` that resumes in ``results/NAME-<cfg.name>``."""
    return _Job(
        name,
        config,
        run,
        dtype=lambda c: c.scenario.dtype,
        preflight=_nested_scenario_reachable,
        resumable=True,
        default_out=lambda c: f"{name}-{c.name}",
    )


def _jobs() -> dict[str, _Job]:
    """The commands; their config modules import neither JAX nor MuJoCo nor
    OpenCV, so a refused config is refused at once."""
    from jaxservo.calibrate_config import CalibrateConfig
    from jaxservo.compare_config import CompareConfig
    from jaxservo.paper_config import DepthTablesConfig
    from jaxservo.scenario_config import RunConfig
    from jaxservo.study_config import StudyConfig
    from jaxservo.tune_config import TuneConfig
    from jaxservo.vision_config import VisionDepthConfig, VisionServoConfig

    own_dtype = lambda c: c.dtype  # noqa: E731
    return {
        "run": _Job(
            "run", RunConfig, _run_arm, dtype=own_dtype, preflight=_scenario_reachable, prepare=_prepare_run
        ),
        "depth-tables": _Job("depth-tables", DepthTablesConfig, _depth_tables, dtype=own_dtype),
        "compare-opencv": _Job("compare-opencv", CompareConfig, _compare, dtype=own_dtype),
        "study": dataclasses.replace(_resumable("study", StudyConfig, _study), finished=_study_finished),
        "tune": _resumable("tune", TuneConfig, _tune),
        "vision-depth": _Job("vision-depth", VisionDepthConfig, _vision),
        "vision-servo": _Job(
            "vision-servo", VisionServoConfig, _vision, preflight=_nested_scenario_reachable
        ),
        "calibrate": _Job("calibrate", CalibrateConfig, _calibrate),
    }


# --------------------------------------------------------------------------- driver


def _config_path(args) -> str | None:
    pos = getattr(args, "file", None)
    if pos and args.config and pos != args.config:
        raise _Usage(f"the config is given twice ({pos} and --config {args.config}); give it once")
    return args.config or pos


class _Usage(Exception):
    """A bad combination of command-line arguments (exit 2)."""


def _host_devices(args) -> int | None:
    import os

    n = getattr(args, "host_devices", None)
    if n is None:
        return None
    return n if n > 0 else (os.cpu_count() or 1)


def _distributed(args) -> int:
    """Start ``jax.distributed`` if asked; this process's index."""
    if not getattr(args, "coordinator", None):
        return 0
    if args.num_processes is None or args.process_id is None:
        raise _Usage("--coordinator needs --num-processes and --process-id")
    if not 0 <= args.process_id < args.num_processes:
        raise _Usage(f"--process-id must be in [0, {args.num_processes - 1}], got {args.process_id}")
    import jax

    jax.distributed.initialize(
        coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
    )
    return jax.process_index()


def _drive(job: _Job, args) -> int:
    from jaxservo import config as cfgmod
    from jaxservo import io

    path = _config_path(args)
    cls = job.config
    source = path or f"the built-in {job.name} config"
    try:
        cfg = cfgmod.load(cls, path) if path else cls()
        if not path:
            cfg.check()
    except cfgmod.ConfigError as e:
        raise e if e.source else e.at(source) from None
    out = (
        Path(args.out)
        if args.out
        else Path("results")
        / (job.default_out(cfg) if job.default_out else f"{job.name}-{datetime.datetime.now():%Y%m%d-%H%M%S}")
    )
    # The folder is checked before the (slower) scenario checks, and again when claimed.
    io.check_folder(out, job.name, resumable=job.resumable, force=args.force)
    from jaxservo import _checked

    record, preflight = None, job.preflight is not None and not job.finished(cfg, out)
    if preflight:
        record = _checked.record_path(job.name, cfgmod.to_dict(cfg), job.dtype(cfg), _host_devices(args))
        preflight = not _checked.passed(record)  # passed before on the same inputs: skipped
    valid = f"{source}: a valid {job.name} config; {out} can take its results"
    if args.check and not preflight and not getattr(args, "coordinator", None):
        print(valid)
        return 0
    # Only now JAX: the checks above import neither it nor MuJoCo nor OpenCV.
    from jaxservo.runtime import configure_jax

    configure_jax(job.dtype(cfg), _host_devices(args))
    pid = _distributed(args)
    try:
        if preflight:
            if job.prepare is not None and not args.check:
                _start_prepare(job, cfg)
            job.preflight(cfg)
            _checked.remember(record)
    except cfgmod.ConfigError as e:
        raise e.at(source) from None
    if args.check:
        print(valid)
        return 0
    print(f"{job.name}: writing to {out}" + (" (run again to resume)" if job.resumable else ""), flush=True)
    args._out = out
    if pid != 0:  # processes other than 0 write chunks only; process 0 owns the folder
        job.run(cfg, out, args)
        return 0
    with io.job_folder(out, job.name, cfgmod.to_dict(cfg), resumable=job.resumable, force=args.force):
        res = job.run(cfg, out, args)
    if res["text"]:
        print(res["text"])
    for f in res["figures"]:
        print(f"figure: {out / f}")
    for what, p in res["files"].items():
        print(f"{what}: {p}")
    return 0


def _merge(args) -> int:
    from jaxservo.study_folder import load_study

    cfg = load_study(args.dir)
    from jaxservo.runtime import configure_jax
    from jaxservo.study_runner import finish

    configure_jax(cfg.scenario.dtype)
    summary = finish(cfg, args.dir)
    print(summary["text"])
    return 0


def _interrupted(args) -> None:
    from jaxservo import io

    out = getattr(args, "_out", None)
    if out is None or not io.folder_was_kept(out):
        print("jaxservo: interrupted; nothing was written", file=sys.stderr)
    elif args.command in ("study", "tune"):
        what = "the finished chunks" if args.command == "study" else "the finished steps"
        print(
            f"jaxservo: interrupted; {what} are kept in {out}: run the same command to resume",
            file=sys.stderr,
        )
    else:
        print(
            f"jaxservo: interrupted; {out} is incomplete (its job.json says 'running'):"
            " run the same command with --force to redo it",
            file=sys.stderr,
        )


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line (no usage block): exit 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_BAD_INPUT)


class _Version(argparse.Action):
    """``--version``, whose version is looked up only when asked (it takes a while)."""

    def __init__(self, option_strings, dest, **kw):
        super().__init__(
            option_strings,
            argparse.SUPPRESS,
            nargs=0,
            default=argparse.SUPPRESS,
            help="show program's version number and exit",
        )

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"jaxservo {_version()}", flush=True)
        parser.exit()


def _parser() -> argparse.ArgumentParser:
    doc = __doc__.split("\n\n")
    parser = _Parser(
        prog="jaxservo",
        description=doc[0].replace("\n", " "),
        epilog=doc[-1].replace("``", "'"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    def job_parser(name: str, help_: str, positional: bool = False, **kw) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=help_, **kw)
        if positional:
            p.add_argument("file", nargs="?", metavar="FILE", help="the YAML config (same as --config)")
        p.add_argument("--config", metavar="FILE", help="YAML config (default: the built-in one)")
        p.add_argument("--out", metavar="DIR", help="output folder (default: under results/)")
        p.add_argument(
            "--force",
            action="store_true",
            help="write into a folder that holds other files or a finished result",
        )
        p.add_argument("--check", action="store_true", help="validate the config and --out, then stop")
        return p

    for name, help_ in (
        ("run", "the paper's eye-in-hand arm experiment in MJX (Figs. 5-9)"),
        ("depth-tables", "reproduce the paper's depth Tables I-VIII"),
        ("compare-opencv", "compare the depth solvers with OpenCV's"),
        ("calibrate", "camera intrinsics and hand-eye calibration from rendered ChArUco board views"),
    ):
        job_parser(name, help_)
    p = job_parser("study", "a Monte Carlo sensitivity study (run again to resume)", positional=True)
    p.add_argument(
        "--host-devices",
        type=int,
        default=0,
        help="CPU devices to shard the episodes over (default 0: one per core)",
    )
    p.add_argument(
        "--coordinator", metavar="HOST:PORT", help="jax.distributed coordinator (multi-process runs)"
    )
    p.add_argument("--num-processes", type=int, help="number of processes (with --coordinator)")
    p.add_argument("--process-id", type=int, help="this process's index (with --coordinator)")
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    p = job_parser(
        "tune", "tune the gains by gradient descent through the rollout (run again to resume)", True
    )
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    p = job_parser("vision", "rendered images and OpenCV vertex detection in the loop")
    p.add_argument(
        "job",
        choices=("depth", "servo"),
        help="depth: Tables VII-VIII from images; servo: a closed-loop episode",
    )
    p = sub.add_parser("merge", help="merge and summarise a study folder's chunks")
    p.add_argument("dir", metavar="DIR", help="the study folder")
    return parser


@contextlib.contextmanager
def _no_lost_interrupts():
    """Ctrl-C that lands in a garbage-collection callback or a ``__del__`` (JAX
    has one that runs often) is printed as "Exception ignored" and lost, and the
    job goes on. Raise it again in the main thread instead, once the callback has
    returned (from a timer thread 50 ms later: raised here, it would be lost again), and
    print no traceback."""
    import threading

    previous = sys.unraisablehook

    def hook(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            timer = threading.Timer(0.05, _thread.interrupt_main)
            timer.daemon = True
            timer.start()
        else:
            previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous


def main(argv: list[str] | None = None) -> int:
    """The ``jaxservo`` command: returns the exit status (0, 1 on a failure of the
    job itself, 2 on bad input, 130 on Ctrl-C)."""
    with _no_lost_interrupts():
        return _main(argv)


#: Python's cyclic garbage collector in the ``jaxservo`` executable: a young
#: generation of 50,000 objects instead of 700 (then 20 and 10 collections per
#: older one, as by default). JAX's import and the loading of a program allocate
#: millions of objects that live to the end of the process; with the default
#: thresholds collecting them took 0.6 s of a warm ``jaxservo run`` (0.19 s now,
#: the same peak memory).
GC_THRESHOLDS = (50_000, 20, 10)


def start_process() -> None:
    """Process settings of the ``jaxservo`` executable (:data:`GC_THRESHOLDS`);
    the library and :func:`main` change none."""
    import gc

    gc.set_threshold(*GC_THRESHOLDS)


def console() -> None:
    """The ``jaxservo`` executable: :func:`start_process`, :func:`main`, then the
    exit handlers and a direct exit with its status. Skipped: only the
    interpreter's teardown of its modules (about 0.5 s once JAX has run: the
    freeing of XLA's executables and threads); every file is closed and written
    by then. An uncaught exception propagates as usual."""
    start_process()
    exit_now(main())


def exit_now(code: int) -> None:
    """End the process with ``code`` after its exit handlers, without the
    interpreter's teardown (:func:`console`)."""
    sys.stdout.flush()
    sys.stderr.flush()
    run_exit_handlers = getattr(atexit, "_run_exitfuncs", None)  # CPython's
    if run_exit_handlers is None:
        sys.exit(code)
    run_exit_handlers()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    from jaxservo import config as cfgmod
    from jaxservo import io

    try:
        if args.command == "merge":
            return _merge(args)
        name = f"vision-{args.job}" if args.command == "vision" else args.command
        return _drive(_jobs()[name], args)
    except KeyboardInterrupt:
        _interrupted(args)
        return EXIT_INTERRUPTED
    except (cfgmod.ConfigError, io.FolderError, _Usage) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    except Exception as e:
        finish = _raised(e, "jaxservo.study_runner:FinishError")
        if _raised(e, "jaxservo.study_folder:StudyError", "jaxservo.tune_runner:TuneError") and not finish:
            _err(str(e))
            return EXIT_BAD_INPUT
        if (
            finish
            or isinstance(e, OSError)
            or _raised(e, "jaxservo.render:RenderError", "jaxservo.calibrate:CalibrationError")
        ):
            _err(f"{type(e).__name__}: {e}")
            return 1
        raise


def _raised(e: BaseException, *classes: str) -> bool:
    """Whether ``e`` is an instance of one of ``classes`` (``"module:Class"``),
    without importing a module (importing JAX would cost seconds): an exception
    of a class whose module was never imported cannot have been raised."""
    for name in classes:
        module, _, cls = name.partition(":")
        mod = sys.modules.get(module)
        if mod is not None and isinstance(e, getattr(mod, cls)):
            return True
    return False


if __name__ == "__main__":
    console()
