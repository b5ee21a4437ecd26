"""Benchmark: how long each ``jaxservo`` command takes from the shell, cold (an
empty persistent compilation cache) and warm (the cache the cold run filled),
each in a new process, with the compile time split into tracing, lowering and
XLA, the programs compiled and the persistent-cache hits (issue 27).

Every run is a new Python process (``python experiments/bench_latency.py
--worker RESULT.json -- ARGV...``) that installs the compile-event listeners
(:class:`CompileEvents`: registered the moment JAX's monitoring module is
imported, so a command that never imports JAX is not made to) and then calls
``jaxservo.cli.main(ARGV)``, as ``python -m jaxservo.cli ARGV`` would. Its wall
time (``wall_s``) is measured from outside, from the spawn to the exit: the
interpreter's start and every import are in it. Cold runs get
``JAXSERVO_JAX_CACHE`` set to a new empty folder, warm runs that folder after
the cold run filled it; every run writes to a new ``--out`` folder. Cold is
about JAX's cache only: Python's bytecode and the OS's file cache are warm in both.

Cases (``--cases``: names or groups, comma-separated; default all):

- ``run``: ``jaxservo run`` on its built-in default config;
- ``refuse-*`` (group ``refuse``): per command, its shipped config with one bad
  field (:data:`REFUSALS`), which must exit 2: the "refusal within 1 s" goal;
- ``check-*`` (group ``check``): ``--check`` of each config in ``configs/``, with
  the command that takes it (:data:`CHECK_COMMANDS`);
- ``study``: ``jaxservo study`` on a small camera study this script writes
  (:data:`STUDY_YAML`: 2 conditions x 8 episodes of 20 s, chunks of 8);
  ``study_resume``: the same command again on the finished folder (it re-merges;
  cold: on the cold run's folder with a new empty cache, warm: on the warm run's
  folder with the study's cache); ``study_half``: resumed on a copy of that
  folder without its last chunk and its merged results (half the episodes to
  run: the "resume within 5 s plus the remaining episodes" goal);
- ``tune_grad``: one tuning gradient of ``configs/tune.yaml`` as shipped
  (``gradient: forward``), as ``experiments/bench_compile.py`` computes it
  (``tune_grad_reverse``: the same gradient in reverse mode with per-frame
  remat, only when named);
- ``depth_tables``: ``jaxservo depth-tables --config configs/depth_tables_quick.yaml``;
- ``compare_opencv``: ``jaxservo compare-opencv`` (built-in default: 10,000 poses);
- ``vision_depth``: ``jaxservo vision depth`` on :data:`VISION_DEPTH_YAML` (the
  default with 20 poses per range instead of 200);
- ``vision_servo``: ``jaxservo vision servo`` on :data:`VISION_SERVO_YAML` (the
  default episode cut to 5 s, without the video; the MJX comparison kept);
- ``calibrate``: ``jaxservo calibrate`` (built-in default).

``--repeat N`` runs each ``refuse-*`` and ``check-*`` case N times cold and N
times warm (each cold run on its own empty cache), ``--repeat-jobs N`` every
other case (a shared machine's noise: the same warm ``jaxservo run`` took
5.1-8.5 s from one run to the next): ``wall_s`` is then the median,
``wall_s_min`` the fastest, ``wall_s_all`` every run, and the other fields are
the median run's.

  python experiments/bench_latency.py [--cases refuse,check,study] [--repeat 5] [--repeat-jobs 3] [--out docs/bench/latency.json]

The JSON (written after every case, so an interrupted run keeps what it measured;
experiments/speed_table.py renders it)::

    {"benchmark": "bench_latency", "what": str, "unit": "s", "repeat": int,
     "git": {"commit": str, "dirty": bool},  # the checkout measured
     "environment": {...},                  # experiments/_bench_env.environment()
     "cases": [{"case", "what", "argv": [str] ($TMP: the run's work folder),
                "expect_exit": int, "source_changed": bool (jaxservo/*.py changed
                between the case's first and last run: its warm is not comparable),
                "cold": RUN, "warm": RUN}]}
    RUN = {"wall_s", "exit", "process_s" (from the worker's first line to its end),
           "trace_s", "lower_s", "xla_s" (sums over the process; a persistent-cache
           hit's load counts as XLA time), "compiles" (the programs XLA compiled or,
           on a hit, loaded from the cache), "cache_hits", "jax_imported": bool,
           "largest": [[name, xla_s]] (the compiles over 0.5 s, longest first, 6 at most),
           "runs", "wall_s_min", "wall_s_all"}
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time

_T0 = time.perf_counter()  # a worker's start (its imports so far: the interpreter's)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: JAX's monitoring events summed, by the key they are reported under.
EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "xla_s",
}
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
LARGEST_OVER_S = 0.5
_MONITORING = "jax._src.monitoring"


# --------------------------------------------------------------------------- the listeners


class CompileEvents:
    """The sums of JAX's compile events in this process: seconds of tracing,
    lowering and XLA compilation, the number of XLA compiles and of persistent
    cache hits, and the compiles over :data:`LARGEST_OVER_S` by name.

    :meth:`listen` registers the listeners now (importing JAX);
    :meth:`listen_on_import` registers them when JAX's monitoring module is
    first imported (it is among JAX's first), importing nothing itself."""

    def __init__(self) -> None:
        self.sums = {k: 0.0 for k in EVENTS.values()}
        self.compiles = 0
        self.cache_hits = 0
        self.largest: list[tuple[str, float]] = []

    def on_duration(self, event: str, duration: float, **kw) -> None:
        key = EVENTS.get(event)
        if key is None:
            return
        self.sums[key] += duration
        if key == "xla_s":
            self.compiles += 1
            if duration > LARGEST_OVER_S:
                self.largest.append((str(kw.get("fun_name", "?")), duration))

    def on_event(self, event: str, **kw) -> None:
        if event == CACHE_HIT_EVENT:
            self.cache_hits += 1

    def register(self, monitoring) -> None:
        """Register on ``monitoring`` (``jax.monitoring`` or the module behind it)."""
        monitoring.register_event_duration_secs_listener(self.on_duration)
        monitoring.register_event_listener(self.on_event)

    def listen(self) -> None:
        from jax import monitoring

        self.register(monitoring)

    def listen_on_import(self) -> None:
        if _MONITORING in sys.modules:
            self.register(sys.modules[_MONITORING])
        else:
            sys.meta_path.insert(0, _AfterImport(_MONITORING, self.register))

    def summary(self) -> dict:
        top = sorted(self.largest, key=lambda x: -x[1])[:6]
        return {
            **{k: round(v, 3) for k, v in self.sums.items()},
            "compiles": self.compiles,
            "cache_hits": self.cache_hits,
            "largest": [[n, round(d, 3)] for n, d in top],
        }


class _AfterImport:
    """A meta-path finder that calls ``callback(module)`` once the module ``name``
    has been executed (found by the other finders), then leaves ``sys.meta_path``."""

    def __init__(self, name: str, callback) -> None:
        self.name, self.callback = name, callback

    def find_spec(self, fullname, path=None, target=None):
        if fullname != self.name:
            return None
        sys.meta_path.remove(self)
        import importlib.util

        spec = importlib.util.find_spec(fullname)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module, callback = spec.loader.exec_module, self.callback

        def run(module):
            exec_module(module)
            callback(module)

        spec.loader.exec_module = run  # this module's own loader object
        return spec


# --------------------------------------------------------------------------- the worker


def _tune_grad(gradient: str | None) -> int:
    import dataclasses

    import jax

    from jaxservo import config
    from jaxservo.runtime import configure_jax
    from jaxservo.tune import TuneConfig, initial_params
    from jaxservo.tune_runner import compiled, host_array, setup

    configure_jax()
    cfg = config.load(TuneConfig, os.path.join(ROOT, "configs", "tune.yaml"))
    cfg = cfg if gradient is None else dataclasses.replace(cfg, gradient=gradient)
    sc, train, _ = setup(cfg)
    jax.block_until_ready(compiled(cfg).grad(sc, host_array(initial_params(cfg)), train))
    return 0


#: The worker's in-process cases (``:name`` in place of a command line).
PY_CASES = {"tune_grad": lambda: _tune_grad(None), "tune_grad_reverse": lambda: _tune_grad("reverse")}


def worker(result: str, argv: list[str]) -> int:
    """Run ``jaxservo.cli.main(argv)`` (or ``PY_CASES[argv[0][1:]]()`` for
    ``:name``) with the listeners installed; write its :data:`RUN` fields
    (less the outside wall time) to ``result``; return its exit status."""
    events = CompileEvents()
    events.listen_on_import()
    rc = 1
    try:
        if argv and argv[0].startswith(":"):
            rc = PY_CASES[argv[0][1:]]()
        else:
            from jaxservo import cli

            rc = cli.main(argv)
    except SystemExit as e:  # argparse's usage errors
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        doc = {
            "exit": rc,
            "process_s": round(time.perf_counter() - _T0, 3),
            **events.summary(),
            "jax_imported": "jax" in sys.modules,
        }
        with open(result, "w", encoding="utf-8") as f:
            json.dump(doc, f)
    return rc


def spawn(argv: list[str], cache: str, log: str | None = None) -> dict:
    """One worker process on ``argv`` with ``JAXSERVO_JAX_CACHE=cache``: its
    :data:`RUN` dict, ``wall_s`` measured here from the spawn to the exit. Its
    output goes to ``log`` (default: discarded; its last 2,000 characters are
    in ``"output_tail"`` where it wrote no result or exited non-zero)."""
    import subprocess
    import tempfile

    env = dict(os.environ, JAXSERVO_JAX_CACHE=cache)
    fd, result = tempfile.mkstemp(prefix="bench_latency.", suffix=".json")
    os.close(fd)
    os.unlink(result)
    logf = log or result + ".log"
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", result, "--", *argv]
    try:
        with open(logf, "wb") as out:
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
            wall = time.perf_counter() - t0
        try:
            with open(result, encoding="utf-8") as f:
                doc = json.load(f)
        except (OSError, ValueError):
            doc = {"exit": proc.returncode, "no_result": True}
        if proc.returncode != doc["exit"] or doc.get("no_result") or doc["exit"] != 0:
            with open(logf, "rb") as f:
                doc["output_tail"] = f.read()[-2000:].decode("utf-8", "replace")
        doc["exit"] = proc.returncode
        doc["wall_s"] = round(wall, 3)
        return doc
    finally:
        for p in (result, None if log else logf):
            if p and os.path.exists(p):
                os.unlink(p)


# --------------------------------------------------------------------------- the cases

FLAG = "--xla_cpu_use_fusion_emitters=false"
REPEATED = ("refuse", "check")

#: A small camera study: 2 conditions x 8 episodes of the paper's 20 s scenario, chunks of 8.
STUDY_YAML = """\
name: bench-latency
backend: camera
episodes_per_condition: 8
rounding: [true]
noise_px: [0.0, 1.0]
interaction: [paper]
depth_source: [estimated]
chunk_size: 8
seed: 0
"""
#: ``jaxservo vision depth``'s default with 20 poses per range instead of 200.
VISION_DEPTH_YAML = "poses_per_range: 20\n"
#: ``jaxservo vision servo``'s default episode cut to 5 s (152 frames) and no video
#: (the 20 s default renders 607 frames: about 7 min on a busy 2-core machine).
VISION_SERVO_YAML = "scenario: {duration: 5.0}\nvideo: false\n"

#: command -> (its shipped config, the field set, its bad value, what is wrong).
REFUSALS = {
    "run": ("run.yaml", ("gain", "l0"), -1.0, "gain.l0: -1"),
    "depth-tables": ("depth_tables.yaml", ("poses_per_range",), 0, "poses_per_range: 0"),
    "compare-opencv": ("compare_opencv.yaml", ("poses",), -5, "poses: -5"),
    "calibrate": ("calibrate.yaml", ("views",), 0, "views: 0"),
    "study": ("sensitivity.yaml", ("episodes_per_conditon",), 8, "an unknown field (episodes_per_conditon)"),
    "tune": ("tune.yaml", ("optimizer", "learning_rate"), -0.1, "optimizer.learning_rate: -0.1"),
    "vision depth": ("vision_depth.yaml", ("supersample",), 0, "supersample: 0"),
    "vision servo": ("vision_servo.yaml", ("scenario", "gain", "l0"), -1.0, "scenario.gain.l0: -1"),
}
#: A shipped config's file-name prefix -> the command that takes it (longest prefix first).
CHECK_COMMANDS = (
    ("run", "run"),
    ("depth_tables", "depth-tables"),
    ("compare_opencv", "compare-opencv"),
    ("calibrate", "calibrate"),
    ("sensitivity", "study"),
    ("tune", "tune"),
    ("vision_depth", "vision depth"),
    ("vision_servo", "vision servo"),
)


class Case:
    """One measured case: ``argv(work, phase, i)`` is its command line for the
    ``i``-th run of ``phase`` ("cold" or "warm") in its work folder."""

    def __init__(self, name, group, what, argv, expect_exit=0, prepare=None):
        self.name, self.group, self.what = name, group, what
        self.argv, self.expect_exit, self.prepare = argv, expect_exit, prepare


def _cmd(command: str) -> list[str]:
    return command.split()


def _out(work, phase, i):
    return os.path.join(work, f"out-{phase}-{i}")


def _write_bad(command: str, work: str) -> str:
    import yaml

    file, field, value, _ = REFUSALS[command]
    with open(os.path.join(ROOT, "configs", file), encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    node = doc
    for k in field[:-1]:
        node = node.setdefault(k, {})
    if field[-1] == "episodes_per_conditon":  # the typo in place of the real field
        doc.pop("episodes_per_condition", None)
    node[field[-1]] = value
    path = os.path.join(work, f"bad-{command.replace(' ', '-')}.yaml")
    with open(path, "w", encoding="utf-8") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
    return path


def _write(work: str, name: str, text: str) -> str:
    path = os.path.join(work, name)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    return path


def _check_command(config: str) -> str | None:
    stem = os.path.splitext(config)[0]
    for prefix, command in sorted(CHECK_COMMANDS, key=lambda x: -len(x[0])):
        if stem == prefix or stem.startswith(prefix + "_"):
            return command
    return None


def cases() -> list[Case]:
    out: list[Case] = []

    def simple(name, what, command, extra=()):
        out.append(Case(name, name, what, lambda w, p, i: [*_cmd(command), *extra, "--out", _out(w, p, i)]))

    simple("run", "jaxservo run (built-in default config: the paper's arm experiment)", "run")
    for command, (file, _, _, bad) in REFUSALS.items():
        out.append(
            Case(
                f"refuse-{command.replace(' ', '-')}",
                "refuse",
                f"jaxservo {command} refusing configs/{file} with {bad} (exit 2)",
                lambda w, p, i, c=command: [*_cmd(c), "--config", _write_bad(c, w), "--out", _out(w, p, i)],
                expect_exit=2,
            )
        )
    for config in sorted(os.listdir(os.path.join(ROOT, "configs"))):
        command = _check_command(config) if config.endswith((".yaml", ".yml")) else None
        if command is None:
            if config.endswith((".yaml", ".yml")):
                print(f"note: configs/{config}: no command known for it, not checked", file=sys.stderr)
            continue
        path = os.path.join(ROOT, "configs", config)
        out.append(
            Case(
                f"check-{os.path.splitext(config)[0]}",
                "check",
                f"jaxservo {command} --config configs/{config} --check",
                lambda w, p, i, c=command, f=path: [
                    *_cmd(c),
                    "--config",
                    f,
                    "--check",
                    "--out",
                    _out(w, p, i),
                ],
            )
        )

    def study_argv(w, p, i):  # a new folder per run
        return ["study", _write(w, "study.yaml", STUDY_YAML), "--no-progress", "--out", _out(w, p, i)]

    def resume_argv(w, p, i):  # the study's first cold / warm folder, every run
        return study_argv(w, p, 0)

    out.append(
        Case(
            "study", "study", "jaxservo study: a camera study of 2 conditions x 8 episodes (20 s)", study_argv
        )
    )
    out.append(
        Case(
            "study_resume",
            "study_resume",
            "the same jaxservo study again on its finished folder (re-merge)",
            resume_argv,
            prepare="study",
        )
    )

    def half_argv(w, p, i):  # a copy of the study's finished folder with its last chunk removed
        half = os.path.join(w, f"half-{p}-{i}")
        shutil.copytree(study_argv(w, p, 0)[-1], half)
        chunks = sorted(os.listdir(os.path.join(half, "chunks")))
        os.remove(os.path.join(half, "chunks", chunks[-1]))
        for name in os.listdir(half):  # the merged results: written again at the end
            if name not in ("chunks", "config.yaml", "job.json"):
                path = os.path.join(half, name)
                shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
        return ["study", _write(w, "study.yaml", STUDY_YAML), "--no-progress", "--out", half]

    out.append(
        Case(
            "study_half",
            "study_resume",
            "the same jaxservo study resumed on a copy of its folder without its last chunk (8 of 16 episodes to run)",
            half_argv,
            prepare="study",
        )
    )
    out.append(
        Case(
            "tune_grad",
            "tune_grad",
            "one tuning gradient, configs/tune.yaml (as shipped: forward mode), in-process",
            lambda w, p, i: [":tune_grad"],
        )
    )
    out.append(
        Case(
            "tune_grad_reverse",
            "tune_grad_reverse",
            "one tuning gradient, configs/tune.yaml, gradient: reverse (per-frame remat), in-process",
            lambda w, p, i: [":tune_grad_reverse"],
        )
    )
    quick = os.path.join(ROOT, "configs", "depth_tables_quick.yaml")
    what = "jaxservo depth-tables --config configs/depth_tables_quick.yaml"
    simple("depth_tables", what, "depth-tables", ("--config", quick))
    simple("compare_opencv", "jaxservo compare-opencv (built-in default: 10,000 poses)", "compare-opencv")

    def with_yaml(name, what, command, text):
        """A command on a config this script writes (``name.yaml`` in the work folder)."""
        out.append(
            Case(
                name,
                name,
                what,
                lambda w, p, i: [
                    *_cmd(command),
                    "--config",
                    _write(w, f"{name}.yaml", text),
                    "--out",
                    _out(w, p, i),
                ],
            )
        )

    with_yaml(
        "vision_depth",
        "jaxservo vision depth (built-in default, 20 poses per range)",
        "vision depth",
        VISION_DEPTH_YAML,
    )
    with_yaml(
        "vision_servo",
        "jaxservo vision servo (built-in default, a 5 s episode, no video)",
        "vision servo",
        VISION_SERVO_YAML,
    )
    simple("calibrate", "jaxservo calibrate (built-in default)", "calibrate")
    return out


#: Cases run only when named (not in the default set).
NOT_BY_DEFAULT = ("tune_grad_reverse",)


# --------------------------------------------------------------------------- the driver


def _combine(runs: list[dict]) -> dict:
    """The median run's fields; ``wall_s`` the median, ``wall_s_min`` the fastest."""
    import statistics

    walls = [r["wall_s"] for r in runs]
    ranked = sorted(runs, key=lambda r: r["wall_s"])
    mid = ranked[(len(runs) - 1) // 2]
    doc = {"wall_s": round(statistics.median(walls), 3), "exit": mid["exit"]}
    doc.update((k, v) for k, v in mid.items() if k not in doc)
    doc["wall_s_min"] = min(walls)
    doc["runs"] = len(runs)
    doc["wall_s_all"] = walls
    return doc


def _fmt(d: dict) -> str:
    wall = f"{d['wall_s']:7.2f} s"
    if d.get("runs", 1) > 1:
        wall += f" (min {d['wall_s_min']:.2f})"
    compile_s = f"trace {d.get('trace_s', 0):.1f} lower {d.get('lower_s', 0):.1f} XLA {d.get('xla_s', 0):.1f}"
    jax_ = "" if d.get("jax_imported", True) else ", no JAX"
    return (
        f"{wall} exit {d['exit']}{jax_}; {d.get('compiles', 0):3d} programs ({compile_s}), "
        f"{d.get('cache_hits', 0)} hits"
    )


def source_digest() -> str:
    """A digest of the package's Python sources: a case whose cold and warm runs
    saw different sources (someone edited the tree meanwhile) is flagged."""
    import hashlib

    h = hashlib.sha1()
    pkg = os.path.join(ROOT, "jaxservo")
    for d, dirs, files in sorted(os.walk(pkg)):
        dirs.sort()
        for f in sorted(files):
            if f.endswith(".py"):
                path = os.path.join(d, f)
                h.update(os.path.relpath(path, pkg).encode())
                with open(path, "rb") as fh:
                    h.update(hashlib.sha1(fh.read()).digest())
    return h.hexdigest()


def _git() -> dict:
    import subprocess

    def git(*a):
        r = subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True)
        return r.stdout.strip() if r.returncode == 0 else None

    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": git("rev-parse", "HEAD"), "dirty": None if status is None else bool(status)}


def _write_json(path: str, doc: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)


def select(spec: str, all_cases: list[Case]) -> list[Case]:
    names = [c.strip() for c in spec.split(",") if c.strip()]
    if not names or names == ["all"]:
        return [c for c in all_cases if c.name not in NOT_BY_DEFAULT]
    chosen, unknown = [], []
    for n in names:
        hit = [c for c in all_cases if n in (c.name, c.group)]
        if not hit:
            unknown.append(n)
        chosen += [c for c in hit if c not in chosen]
    if unknown:
        groups = sorted({c.group for c in all_cases} | {c.name for c in all_cases})
        raise SystemExit(f"bench_latency: --cases: unknown {unknown} (choose from {', '.join(groups)})")
    order = {c.name: i for i, c in enumerate(all_cases)}
    return sorted(chosen, key=lambda c: order[c.name])


def main(argv: list[str] | None = None) -> int:
    import argparse
    import shutil
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="all", help="case names or groups, comma-separated (default: all)")
    ap.add_argument("--out", default=os.path.join("docs", "bench", "latency.json"))
    ap.add_argument(
        "--repeat", type=int, default=1, help="runs of each refuse-* / check-* case, cold and warm"
    )
    ap.add_argument("--repeat-jobs", type=int, default=1, help="runs of each other case, cold and warm")
    ap.add_argument("--keep", action="store_true", help="keep the work folders (printed) and the logs")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.repeat_jobs < 1:
        ap.error("--repeat and --repeat-jobs must be at least 1")
    all_cases = cases()
    chosen = select(args.cases, all_cases)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _bench_env import environment

    os.environ.setdefault("XLA_FLAGS", FLAG)  # what the workers inherit, and what the JSON records
    started = environment()
    print(
        f"machine: {started['cpu_model']}, {started['cpu_count']} cores, load {started['load_avg']['start']}",
        flush=True,
    )
    root = tempfile.mkdtemp(prefix="bench_latency.")
    rows: list[dict] = []
    wrong: list[str] = []
    changed: list[str] = []
    git = _git()
    study_state: dict[str, str] = {}  # the study's folders and cache, for study_resume

    def doc() -> dict:
        return {
            "benchmark": "bench_latency",
            "what": "Command latency from the shell, cold (empty persistent compilation cache) and warm "
            "(its hit), each in a new process",
            "unit": "s",
            "repeat": args.repeat,
            "repeat_jobs": args.repeat_jobs,
            "git": git,
            "environment": environment(started),
            "cases": rows,
        }

    def one(case: Case, work: str, phase: str, i: int, cache: str, logs: str) -> tuple[dict, list[str]]:
        argv = case.argv(work, phase, i)
        return spawn(argv, cache, os.path.join(logs, f"{phase}-{i}.log")), argv

    def shown(a: str) -> str:  # the JSON's argv: paths in the checkout relative to it
        if a.startswith(root + os.sep):
            return "$TMP" + a[len(root) :]
        return os.path.relpath(a, ROOT) if a.startswith(ROOT + os.sep) else a

    interrupted = False
    try:
        for case in chosen:
            work = os.path.join(root, case.name)
            os.makedirs(work)
            n = args.repeat if case.group in REPEATED else args.repeat_jobs
            if case.prepare == "study" and not study_state:
                print("  (study_resume: running the study first, unrecorded)", flush=True)
                prep = next(c for c in all_cases if c.name == "study")
                swork = os.path.join(root, "study")
                os.makedirs(swork, exist_ok=True)
                scache = os.path.join(swork, "cache-0")
                os.makedirs(scache)
                spawn(prep.argv(swork, "cold", 0), scache)
                spawn(prep.argv(swork, "warm", 0), scache)
                study_state.update(work=swork, cache=scache)
            cold_runs, warm_runs = [], []
            before = source_digest()
            for i in range(n):
                cache = os.path.join(work, f"cache-{i}")
                os.makedirs(cache)
                if case.prepare == "study":  # on the study's finished folders
                    w = study_state["work"]
                    cold, argv = one(case, w, "cold", i, cache, work)
                    warm, _ = one(case, w, "warm", i, study_state["cache"], work)
                else:
                    cold, argv = one(case, work, "cold", i, cache, work)
                    warm, _ = one(case, work, "warm", i, cache, work)
                cold_runs.append(cold)
                warm_runs.append(warm)
            if case.name == "study":
                study_state.update(work=work, cache=os.path.join(work, "cache-0"))
            row = {
                "case": case.name,
                "what": case.what,
                "argv": [shown(a) for a in argv],
                "expect_exit": case.expect_exit,
                "source_changed": source_digest() != before,
                "cold": _combine(cold_runs),
                "warm": _combine(warm_runs),
            }
            for r in (row["cold"], row["warm"]):
                if "output_tail" in r:
                    r["output_tail"] = r["output_tail"].replace(root, "$TMP")
            rows.append(row)
            if row["source_changed"]:
                changed.append(case.name)
                print(f"  {case.name}: jaxservo's sources changed during the case: warm is not comparable")
            for phase in ("cold", "warm"):
                r = row[phase]
                print(f"  {case.name:32s} {phase} {_fmt(r)}", flush=True)
                if any(x["exit"] != case.expect_exit for x in (cold_runs if phase == "cold" else warm_runs)):
                    wrong.append(f"{case.name} {phase}: exit {r['exit']}, expected {case.expect_exit}")
                    tail = r.get("output_tail", "").strip().splitlines()[-3:]
                    for line in tail:
                        print(f"      | {line}", flush=True)
            _write_json(args.out, doc())
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if args.keep:
            print(f"work folders kept in {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)
    _write_json(args.out, doc())
    print(f"wrote {args.out}" + (f" (interrupted: {len(rows)} case(s) measured)" if interrupted else ""))
    if interrupted:
        return 130
    if changed:
        print(f"bench_latency: jaxservo/ changed during {', '.join(changed)}", file=sys.stderr)
    for w in wrong:
        print(f"bench_latency: unexpected exit: {w}", file=sys.stderr)
    return 1 if wrong else 0


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[1] == "--worker" and sys.argv[3] == "--":
        from jaxservo.cli import exit_now, start_process

        start_process()  # as the jaxservo executable starts
        exit_now(worker(sys.argv[2], sys.argv[4:]))  # and ends
    sys.exit(main())
