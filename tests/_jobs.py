"""The tests' background jobs: one registry of named processes, started by the
session fixture in tests/conftest.py so that their compiles use the second core
while other modules run.

Each :class:`Spec` names the test modules that use the job (it starts only when
one of them is selected), the worker it runs and the jobs it must wait for.
:data:`SPECS` is the start order: a scheduler thread starts the selected jobs in
that order, at most :data:`MAX_RUNNING` processes at once, and a job only after
its prerequisites are done. A job a test asks for (:func:`get`) starts at once,
with its prerequisites, whatever the limit. Tests wait on a job (:meth:`Job.wait`)
for as long as it keeps computing: it is killed only when its processes stop
using CPU (hung), so a busy machine makes it slower, not failed; the wait
shows the job's log tail on failure.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The tests' persistent-cache threshold (conftest.py and every worker): more
#: compiles cached than ``configure_jax``'s default, so reruns are faster.
MIN_COMPILE_TIME_S = 0.2
#: A background job is killed as hung when its processes use no CPU time for
#: this long (a busy machine slows a compile; it does not stop it), and in any
#: case after :data:`HANG_GUARD_S`; ``JAXSERVO_TEST_STALL_S`` overrides the first.
STALL_S = float(os.environ.get("JAXSERVO_TEST_STALL_S", "300"))
HANG_GUARD_S = 3 * 3600.0
#: Background processes started ahead of need at once (2 cores: pytest keeps
#: about one busy); ``JAXSERVO_TEST_JOBS`` overrides it.
MAX_RUNNING = int(os.environ.get("JAXSERVO_TEST_JOBS", "2"))

#: Shared by both studies: the same 8 initial poses (seed 3), a gain of 2 (time
#: constant 0.5 s), real pixels.
COMMON_YAML = """
gain: [{l0: 2.0, linf: 2.0}]
episodes_per_condition: 8
poses: {offset_xy_m: 0.03, offset_z_m: [-0.1, -0.02], tilt_deg: 8.0, roll_deg: [-30.0, 30.0]}
rounding: [false]
seed: 3
"""
#: A small camera study: 16 conditions x 8 poses, chunks of 16 (8 chunks); 4 s
#: episodes, so that exact runs converge.
CAMERA_YAML = (
    COMMON_YAML
    + """
name: test-camera
backend: camera
scenario: {duration: 4.0}
noise_px: [0.0, 1.0]
interaction: [current, paper]
depth_source: [estimated]
side_error: [0.0, 0.05]
hand_eye_deg: [0.0, 5.0]
chunk_size: 16
"""
)
#: The same poses on the arm, 0.2 s (7 frames), noise-free: 8 episodes, one chunk.
ARM_YAML = (
    COMMON_YAML
    + """
name: test-arm
backend: arm
scenario: {duration: 0.2}
chunk_size: 8
"""
)
#: Input files written in the jobs' folder (tests read them from ``Job.root``).
FILES = {"camera.yaml": CAMERA_YAML, "arm.yaml": ARM_YAML}


@dataclasses.dataclass(frozen=True)
class Spec:
    """A background job: ``commands(job)`` gives the ``python -m`` argument lists
    of its ``procs`` processes (each counts one towards :data:`MAX_RUNNING`); it writes
    ``job.out`` (``root / (name + suffix)``). It starts after the jobs ``after``
    are done; ``done(job)`` may say it is done while it still runs (idle: it no
    longer counts towards the limit)."""

    name: str
    modules: tuple[str, ...]
    commands: Callable[[Job], list[tuple]]
    procs: int = 1
    suffix: str = ""
    env: dict[str, str] = dataclasses.field(default_factory=dict)
    after: tuple[str, ...] = ()
    done: Callable[[Job], bool] | None = None
    doc: str = ""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _study_cli(job: Job, *extra) -> tuple:
    return ("jaxservo.cli", "study", job.root / "camera.yaml", "--no-progress", "--out", job.out, *extra)


def _dist(job: Job) -> list[tuple]:
    coord = f"127.0.0.1:{_free_port()}"
    flags = ("--host-devices", 1, "--coordinator", coord, "--num-processes", 2, "--process-id")
    return [_study_cli(job, *flags, i) for i in (0, 1)]


def _tune(mode: str) -> Spec:
    return Spec(
        f"tune-{mode}",
        ("test_tune.py",),
        lambda job: [("tests._tune_job", mode, job.out)],
        suffix=".json",
        doc=f"tests/_tune_job.py {mode}",
    )


#: The registry, in start order: the arm module's job first (its module runs
#: early), then the camera study that fills the persistent cache for the sharded
#: ones, the long compiles, and the jobs only the last modules need.
SPECS: tuple[Spec, ...] = (
    Spec(
        "arm-f32",
        ("test_arm.py",),
        lambda job: [("tests._f32_rollout", job.out)],
        suffix=".npz",
        env={"JAX_ENABLE_X64": "0"},
        doc="the arm rollout at batch 4096 in float32, x64 off (tests/_f32_rollout.py)",
    ),
    Spec(
        "study-killed",
        ("test_study.py",),
        lambda job: [("tests._study_worker", job.root / "camera.yaml", job.out, 2)],
        done=lambda job: len(list((job.out / "chunks").glob("*.parquet"))) >= 2,
        doc="the camera study, idle after two chunks (to be killed); fills the cache",
    ),
    _tune("arm"),
    Spec(
        "study-arm",
        ("test_study.py",),
        lambda job: [("tests._study_worker", job.root / "arm.yaml", job.out, 0)],
        doc="the arm study (its own compile, about a minute)",
    ),
    Spec(
        "study-dev2",
        ("test_study.py",),
        lambda job: [_study_cli(job, "--host-devices", 2)],
        after=("study-killed",),
        doc="the camera study over 2 host devices",
    ),
    Spec(
        "study-dist",
        ("test_study.py",),
        _dist,
        procs=2,
        after=("study-killed",),
        doc="the camera study over 2 jax.distributed processes on the loopback address",
    ),
    _tune("fwd"),
    _tune("f32"),
)
SPEC = {s.name: s for s in SPECS}


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` and its waited-for children
    (``/proc/<pid>/stat``), or None where that cannot be read."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    utime, stime, cutime, cstime = (int(fields[i]) for i in (11, 12, 13, 14))
    return (utime + stime + cutime + cstime) / os.sysconf("SC_CLK_TCK")


class Job:
    """A job's processes (``procs``, from its start), logs (``logs``) and output
    (``out``)."""

    def __init__(self, spec: Spec, root: Path):
        self.spec, self.name, self.root = spec, spec.name, root
        self.out = root / (spec.name + spec.suffix)
        self.procs: list[subprocess.Popen] = []
        self.logs: list[Path] = []
        self.urgent = False
        self.error: BaseException | None = None
        #: When it started and was seen done (``time.monotonic()``).
        self.t_start = self.t_done = None
        self._started = threading.Event()

    @property
    def proc(self) -> subprocess.Popen:
        return self.procs[0]

    @property
    def log(self) -> Path:
        return self.logs[0]

    def started(self) -> bool:
        return self._started.is_set()

    def finished(self) -> bool:
        """Started and every process exited, or ``spec.done`` says so."""
        if not self.started():
            return False
        if all(p.poll() is not None for p in self.procs):
            return True
        return self.spec.done is not None and self.spec.done(self)

    def _start(self, cache: str) -> None:
        try:
            env = {**os.environ, "JAXSERVO_JAX_CACHE": cache, "PYTHONPATH": str(ROOT), **self.spec.env}
            cmds = self.spec.commands(self)
            for i, args in enumerate(cmds):
                log = self.root / (f"{self.name}.log" if len(cmds) == 1 else f"{self.name}-{i}.log")
                with open(log, "wb") as fh:
                    argv = [sys.executable, "-m", *map(str, args)]
                    self.procs.append(
                        subprocess.Popen(argv, env=env, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
                    )
                self.logs.append(log)
        except BaseException as e:  # shown by wait()
            self.error = e
        self.t_start = time.monotonic()
        self._started.set()

    def wait_started(self) -> Job:
        """Wait until the job has started (its prerequisites may run first), up
        to :data:`HANG_GUARD_S`."""
        if not self._started.wait(HANG_GUARD_S):
            raise AssertionError(
                f"job {self.name!r} not started after {HANG_GUARD_S} s (after {self.spec.after})"
            )
        if self.error is not None:
            raise AssertionError(f"job {self.name!r} did not start: {self.error!r}")
        return self

    def cpu_seconds(self) -> float | None:
        """CPU time used so far by the job's processes (Linux ``/proc``; None elsewhere)."""
        total = 0.0
        for p in self.procs:
            t = _cpu_seconds(p.pid)
            if t is None:
                return None
            total += t
        return total

    def wait(self) -> Job:
        """Wait until every process exits, and assert they succeeded; on failure,
        or when the processes used no CPU time for :data:`STALL_S` seconds (hung,
        not merely slow: a busy machine slows a compile, it does not stop it),
        kill the rest and show the log tails. No limit on the time a job that
        keeps computing may take, but :data:`HANG_GUARD_S` overall."""
        self.wait_started()
        start = time.monotonic()
        last_cpu, last_progress = self.cpu_seconds(), start
        while any(p.poll() is None for p in self.procs):
            now = time.monotonic()
            failed = any(p.returncode not in (None, 0) for p in self.procs)
            cpu = self.cpu_seconds()
            if cpu is not None and last_cpu is not None and cpu > last_cpu + 0.5:
                last_cpu, last_progress = cpu, now
            stalled = now - last_progress > STALL_S
            if failed or stalled or now - start > HANG_GUARD_S:
                self.kill()
                what = (
                    "failed"
                    if failed
                    else f"used no CPU time for {STALL_S:.0f} s (hung)"
                    if stalled
                    else f"not done after {HANG_GUARD_S:.0f} s"
                )
                raise AssertionError(f"job {self.name!r} {what}\n{self.tail()}")
            time.sleep(0.1)
        self.t_done = self.t_done or time.monotonic()
        codes = [p.returncode for p in self.procs]
        assert codes == [0] * len(codes), f"job {self.name!r} exited with {codes}\n{self.tail()}"
        return self

    def json(self) -> dict:
        """Wait for the job and return its JSON output."""
        self.wait()
        return json.loads(self.out.read_text())

    def tail(self, n: int = 3000) -> str:
        """The last ``n`` characters of each log."""
        parts = [
            f"--- {log.name}\n" + log.read_text(errors="replace")[-n:] for log in self.logs if log.exists()
        ]
        return "\n".join(parts)

    def kill(self) -> None:
        """Kill the processes still running."""
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


class Registry:
    """The jobs of one session in their folder ``root``, and the scheduler thread
    that starts them."""

    def __init__(self, root: Path, cache: str, names=(), limit: int = MAX_RUNNING):
        self.root, self.cache, self.limit = root, cache, limit
        self.t0 = time.monotonic()
        self.jobs: dict[str, Job] = {}
        self._cv = threading.Condition()
        self._closed = False
        root.mkdir(parents=True, exist_ok=True)
        for fname, text in FILES.items():
            (root / fname).write_text(text)
        for name in names:
            self._add(name)
        self._thread = threading.Thread(target=self._loop, name="test-jobs", daemon=True)
        self._thread.start()

    def _add(self, name: str) -> Job:
        if name not in self.jobs:
            for dep in SPEC[name].after:
                self._add(dep)
            self.jobs[name] = Job(SPEC[name], self.root)
        return self.jobs[name]

    def _urge(self, job: Job) -> None:
        job.urgent = True
        for dep in job.spec.after:
            self._urge(self.jobs[dep])

    def get(self, name: str) -> Job:
        """Job ``name``, now urgent: it starts as soon as its prerequisites are done."""
        with self._cv:
            if self._closed:
                raise RuntimeError("the test jobs were stopped")
            job = self._add(name)
            self._urge(job)
            self._cv.notify_all()
        return job

    def _schedule(self) -> None:
        """Start the urgent jobs that can start, and the others in :data:`SPECS`
        order while they fit in ``limit`` (a job that does not fit waits, and so
        do the ones after it, unless nothing runs)."""
        load = 0
        for job in self.jobs.values():
            if job.started() and job.t_done is None:
                if job.finished():
                    job.t_done = time.monotonic()
                else:
                    load += len(job.procs)
        blocked = False
        for spec in SPECS:
            job = self.jobs.get(spec.name)
            if job is None or job.started() or not all(self.jobs[d].finished() for d in spec.after):
                continue
            if job.urgent or (not blocked and (load == 0 or load + spec.procs <= self.limit)):
                job._start(self.cache)
                load += len(job.procs)
            else:
                blocked = True

    def _loop(self) -> None:
        with self._cv:
            while not self._closed:
                self._schedule()
                self._cv.wait(0.2)

    def stop(self) -> None:
        """Kill every job (no start after this) and write the timeline ``jobs.txt``."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout=10)
        lines = []
        for job in self.jobs.values():
            rel = [f"{t - self.t0:7.1f}" if t else "      -" for t in (job.t_start, job.t_done)]
            job.kill()
            lines.append(
                f"{job.name:14} start {rel[0]} s  done {rel[1]} s  rc {[p.returncode for p in job.procs]}"
            )
        (self.root / "jobs.txt").write_text("\n".join(lines) + "\n")


_REGISTRY: Registry | None = None


def start(root: Path, cache: str, modules) -> Registry:
    """Start the registry for the selected test files ``modules`` (file names,
    e.g. ``"test_study.py"``), with its jobs' folder ``root`` and the persistent
    cache ``cache``."""
    global _REGISTRY
    stop()
    modules = set(modules)
    _REGISTRY = Registry(root, cache, [s.name for s in SPECS if modules & set(s.modules)])
    return _REGISTRY


def get(name: str) -> Job:
    """The job ``name`` of this session (started now if it was not selected)."""
    if _REGISTRY is None:
        raise RuntimeError("no test jobs: tests/conftest.py starts them (session fixture)")
    return _REGISTRY.get(name)


def stop() -> None:
    """Kill every job of this session."""
    global _REGISTRY
    if _REGISTRY is not None:
        _REGISTRY.stop()
        _REGISTRY = None


atexit.register(stop)
