"""experiments/speed_table.py (the README's speed tables from the benchmarks'
JSON) and baselines.poselib_p3p. Fast: no JAX compiles."""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]


def _load_module(name="speed_table"):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


st_mod = _load_module()

ENV = {
    "versions": {"python": "3.11.7", "jax": "0.10.2", "poselib": None, "future_lib": "9.9"},
    "platform": "Linux-test",
    "cpu_model": "Test CPU | 3 GHz",
    "cpu_count": 2,
    "cpus_available": 2,
    "load_avg": {"start": [0.25, 0.5, 0.75], "end": [1.5, 1.0, 0.5]},
    "xla_flags": "--xla_cpu_use_fusion_emitters=false",
    "date_utc": "2026-01-02T03:04:05+00:00",
    "something_new": {"nested": [1, 2]},
}


def depth_doc() -> dict:
    row = lambda dtype, batch, rate, r1, r2, r3, r4, cold, warm: {  # noqa: E731
        "batch": batch,
        "dtype": dtype,
        "solves_per_s": rate,
        "compile_s": cold,
        "compile": {"cold_s": cold, "warm_s": warm, "warm_is": "persistent-cache hit"},
        "ratio_vs_opencv_bare": r1,
        "ratio_vs_opencv_with_depths": r2,
        "ratio_vs_poselib_bare": r3,
        "ratio_vs_poselib_with_depths": r4,
        "extra_key": "ignored",
    }
    return {
        "benchmark": "bench_depth",
        "what": "Triplet depth solves",
        "sizes": [1, 100000],
        "environment": copy.deepcopy(ENV),
        "peers": {
            "opencv": {
                "name": "cv2.solveP3P",
                "bare_solves_per_s": 91185.4,
                "with_depths_solves_per_s": 45130.2,
            },
            "poselib": {
                "name": "poselib.p3p",
                "bare_solves_per_s": 571706.0,
                "with_depths_solves_per_s": 53951.9,
            },
        },
        "jaxservo": [
            row("float32", 1, 10933.3, 0.1199, 0.2422, 0.01912, 0.2026, 2.354, 0.8712),
            row("float64", 100000, 1061234.5, 11.638, 23.515, 1.8563, 19.67, 4.371, 0.951),
        ],
        "accuracy": {"float64": {"problems": 20000, "median": 4.44e-16, "worst": 7.1e-13, "failures": 0}},
    }


def servo_doc() -> dict:
    return {
        "steps": 200,
        "numpy_steps_per_s": 1843.27,
        "jaxservo": [
            {"batch": 1, "compile_s": 5.5, "run_s": 0.01, "steps_per_s": 912.4, "ratio_vs_numpy": 0.4951},
            {
                "batch": 4096,
                "compile_s": 7.25,
                "run_s": 0.8,
                "steps_per_s": 1023456.7,
                "ratio_vs_numpy": 555.24,
            },
        ],
        "final_position_deviation_m": 1e-12,
        "compile": {"cold_s": 7.25, "warm_s": 1.125},
        "environment": copy.deepcopy(ENV),
    }


def visp_doc() -> dict:
    row = lambda source, declared, batch, chunks, rate, ratio: {  # noqa: E731
        "source": source,
        "depth_sources": [source] if declared else None,
        "batch": batch,
        "chunks": chunks,
        "compile_s": 4.5,
        "run_s": 0.5,
        "steps_per_s": rate,
        "ratio_vs_visp": ratio,
    }
    return {
        "benchmark": "bench_visp",
        "steps": 200,
        "visp": {"true": {"iterations_per_s": 79687.2}, "estimated": {"iterations_per_s": 11811.0}},
        "jaxservo": [
            row("true", True, 4096, 2, 1863540.4, 23.386),
            row("true", False, 4096, 1, 321008.0, 4.0283),
            row("estimated", True, 1024, 2, 402161.0, 34.049),
        ],
        "agreement": {
            "true": {"episodes": 256, "max_position_m": 8.06e-15, "max_twist": 1.06e-13},
            "estimated": {"episodes": 256, "max_position_m": 0.0788, "max_twist": 0.774},
        },
        "environment": copy.deepcopy(ENV),
    }


def rollout_doc() -> dict:
    mjx = lambda rate, comp: {"backend": "mjx", "env_steps_per_s": rate, "compile_s": comp}  # noqa: E731
    return {
        "args": {"dtype": "float64", "frames": 30},
        "c_python_loop": {"backend": "c_python_loop", "env_steps_per_s": 18000.4},
        "c_bare": [{"backend": "c_bare", "batch": 64, "env_steps_per_s": 600000.0}],
        "rows": [
            {
                "batch": 64,
                "mjx": mjx(150000.2, 21.5),
                "mjx_no_flag": mjx(1500.0, 30.0),
                "c_bare_env_steps_per_s": 600000.0,
                "ratio_vs_c_bare": 0.25,
                "ratio_vs_c_python_loop": 8.333,
                "flag_speedup": 100.0,
            },
            {
                "batch": 1024,
                "mjx": {**mjx(267000.9, 24.75), "compile": {"cold_s": 24.75, "warm_s": 3.5}},
                "mjx_no_flag": mjx(2600.0, 30.0),
                "c_bare_env_steps_per_s": 580000.0,
                "ratio_vs_c_bare": 0.4603,
                "ratio_vs_c_python_loop": 14.83,
                "flag_speedup": 102.7,
            },
        ],
    }


def generic_doc() -> dict:
    return {
        "what": "Face depth solves",
        "unit": "faces/s",
        "peers": {"ippe": {"name": "cv2 IPPE_SQUARE", "rate": 40000.0}},
        "jaxservo": [
            {"batch": 1000, "rate": 800000.0, "ratios": {"ippe": 20.0}, "dtype": "float64"},
            {
                "batch": 1,
                "rate": 9000.0,
                "ratios": {"ippe": 0.225},
                "compile": {"cold_s": 3.0, "warm_s": 0.5},
            },
        ],
    }


def compile_doc() -> dict:
    def times(total, xla, hits):
        return {
            "total_s": total,
            "trace_s": 6.25,
            "lower_s": 0.5,
            "xla_s": xla,
            "compiles": 12,
            "cache_hits": hits,
            "wall_s": total + 10.0,
        }

    return {
        "benchmark": "bench_compile",
        "cases": [
            {
                "case": "run",
                "what": "jaxservo run",
                "cold": times(24.125, 17.375, 0),
                "warm": times(7.0, 0.25, 12),
            },
            {
                "case": "tune_grad",
                "cold": times(60.0, 53.25, 0),
                "warm": {"total_s": 9.0, "trace_s": 8.0, "lower_s": 0.5, "xla_s": 0.5},
            },
        ],
    }


def latency_doc() -> dict:
    def run(wall, exit_, compiles, trace, lower, xla, hits, **extra):
        return {
            "wall_s": wall,
            "exit": exit_,
            "process_s": wall - 0.5,
            "trace_s": trace,
            "lower_s": lower,
            "xla_s": xla,
            "compiles": compiles,
            "cache_hits": hits,
            "jax_imported": True,
            "largest": [["jit(rollout_batch)", 12.5]],
            **extra,
        }

    return {
        "benchmark": "bench_latency",
        "what": "Command latency",
        "repeat": 3,
        "environment": {**copy.deepcopy(ENV), "cpu_avx512": True},
        "cases": [
            {
                "case": "run",
                "what": "jaxservo run",
                "argv": ["run", "--out", "$TMP/run/out-cold-0"],
                "expect_exit": 0,
                "cold": run(46.25, 0, 99, 9.125, 2.5, 27.375, 0),
                "warm": run(15.5, 0, 41, 8.75, 2.25, 1.125, 58),
            },
            {
                "case": "refuse-run",
                "expect_exit": 2,
                "source_changed": True,
                "cold": {
                    **run(
                        0.875, 2, 0, 0.0, 0.0, 0.0, 0, runs=3, wall_s_min=0.75, wall_s_all=[0.75, 0.875, 1.0]
                    ),
                    "jax_imported": False,
                },
                "warm": run(0.625, 1, 0, 0.0, 0.0, 0.0, 0),
            },
        ],
    }


DOCS = {
    "bench_latency": latency_doc,
    "bench_compile": compile_doc,
    "bench_depth": depth_doc,
    "bench_servo": servo_doc,
    "bench_visp": visp_doc,
    "bench_rollout": rollout_doc,
    "bench_face": generic_doc,
}

# The required fields of each schema (the script's docstring), as paths.
_DEPTH_ROW = [
    "batch",
    "dtype",
    "solves_per_s",
    "ratio_vs_opencv_bare",
    "ratio_vs_opencv_with_depths",
    "ratio_vs_poselib_bare",
    "ratio_vs_poselib_with_depths",
    ("compile", "cold_s"),
    ("compile", "warm_s"),
]
REQUIRED = {
    "bench_depth": [
        ("peers",),
        ("peers", "opencv"),
        ("peers", "opencv", "bare_solves_per_s"),
        ("peers", "opencv", "with_depths_solves_per_s"),
        ("peers", "poselib", "bare_solves_per_s"),
        ("peers", "poselib", "with_depths_solves_per_s"),
        ("jaxservo",),
    ]
    + [("jaxservo", i, *((k,) if isinstance(k, str) else k)) for i in (0, 1) for k in _DEPTH_ROW],
    "bench_servo": [
        ("steps",),
        ("numpy_steps_per_s",),
        ("jaxservo",),
        ("compile", "cold_s"),
        ("compile", "warm_s"),
    ]
    + [("jaxservo", i, k) for i in (0, 1) for k in ("batch", "steps_per_s", "ratio_vs_numpy")],
    "bench_visp": [("steps",), ("jaxservo",), ("visp", "true", "iterations_per_s")]
    + [
        ("jaxservo", i, k)
        for i in (0, 2)
        for k in ("source", "batch", "chunks", "steps_per_s", "ratio_vs_visp", "compile_s")
    ]
    + [("agreement", "true", k) for k in ("episodes", "max_position_m", "max_twist")],
    "bench_rollout": [("c_python_loop",), ("c_python_loop", "env_steps_per_s"), ("rows",)]
    + [
        ("rows", i, *k)
        for i in (0, 1)
        for k in (
            ("batch",),
            ("mjx",),
            ("mjx", "env_steps_per_s"),
            ("c_bare_env_steps_per_s",),
            ("ratio_vs_c_bare",),
            ("ratio_vs_c_python_loop",),
        )
    ]
    + [("rows", 1, "mjx", "compile", "cold_s"), ("rows", 1, "mjx", "compile", "warm_s")],
    "bench_compile": [("cases",), ("cases", 1, "case")]
    + [("cases", 0, k, q) for k in ("cold", "warm") for q in ("total_s", "trace_s", "lower_s", "xla_s")]
    + [("cases", 1, "cold"), ("cases", 1, "warm")],
    "bench_latency": [("cases",), ("cases", 0, "case"), ("cases", 1, "cold"), ("cases", 1, "warm")]
    + [("cases", 0, k, q) for k in ("cold", "warm") for q in ("wall_s", "trace_s", "lower_s", "xla_s")],
    "bench_face": [
        ("what",),
        ("unit",),
        ("peers",),
        ("peers", "ippe", "name"),
        ("peers", "ippe", "rate"),
        ("jaxservo",),
    ]
    + [("jaxservo", i, k) for i in (0, 1) for k in ("batch", "rate", "ratios")]
    + [("jaxservo", i, "ratios", "ippe") for i in (0, 1)],
}
CASES = [(name, path) for name, paths in REQUIRED.items() for path in paths]


def run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = st_mod.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def write(folder: Path, name: str, doc) -> Path:
    path = folder / f"{name}.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def _path_name(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _delete(doc, path):
    x = doc
    for p in path[:-1]:
        x = x[p]
    del x[path[-1]]


def test_depth_table_shows_the_json_numbers(tmp_path):
    code, out, err = run([write(tmp_path, "bench_depth", depth_doc())])
    assert code == 0, err
    rows = [line for line in out.splitlines() if line.startswith("| float")]
    assert rows == [
        "| float32 | 1 | 10,933 | 91,185/s: 0.12x, not yet | 45,130/s: 0.24x, not yet"
        " | 571,706/s: 0.019x, not yet | 53,952/s: 0.2x, not yet | 2.35 / 0.87 |",
        "| float64 | 100000 | 1,061,234 | 91,185/s: 11.6x, ahead | 45,130/s: 23.5x, ahead"
        " | 571,706/s: 1.9x, ahead | 53,952/s: 19.7x, ahead | 4.37 / 0.95 |",
    ]
    assert "vs cv2.solveP3P + depths" in out and "vs poselib.p3p + depths" in out
    assert "float64: median 4.44e-16, worst 7.10e-13, 0 failures of 20000" in out
    machine = next(line for line in out.splitlines() if line.startswith("Machine:"))
    assert "Test CPU \\| 3 GHz, 2 cores" in machine  # a | in a value is escaped
    assert "load average 0.25 at the start, 1.50 at the end" in machine
    assert "jax 0.10.2" in machine and "poselib absent" in machine and "future_lib 9.9" in machine
    assert "XLA_FLAGS=`--xla_cpu_use_fusion_emitters=false`" in machine
    assert "2026-01-02T03:04:05+00:00" in machine


def test_depth_table_without_poselib(tmp_path):
    doc = depth_doc()
    doc["peers"]["poselib"] = None
    doc["peers_absent"] = {"poselib": "PoseLib not installed; pip install -e '.[bench]'"}
    for r in doc["jaxservo"]:
        r["ratio_vs_poselib_bare"] = r["ratio_vs_poselib_with_depths"] = None
    code, out, err = run([write(tmp_path, "bench_depth", doc)])
    assert code == 0, err
    assert "| 45,130/s: 0.24x, not yet | absent | absent | 2.35 / 0.87 |" in out
    assert "poselib.p3p: absent (PoseLib not installed; pip install -e '.[bench]')." in out


def test_servo_rollout_and_generic_tables(tmp_path):
    files = [write(tmp_path, name, make()) for name, make in DOCS.items() if name != "bench_depth"]
    code, out, err = run(files)
    assert code == 0, err
    assert "| free camera, 200 steps | 4096 | 1,023,457 | 1,843/s: 555x, ahead | 7.25 / - |" in out
    assert "| free camera, 200 steps | 1 | 912 | 1,843/s: 0.5x, not yet | 5.50 / - |" in out
    assert "Compile: cold 7.25 s, warm 1.12 s." in out  # 1.125 -> .2f
    assert (
        "| MJX arm, 30 frames, float64 | 64 | 150,000 | 600,000/s: 0.25x, not yet | 18,000/s: 8.3x, ahead | 21.50 / - |"
        in out
    )
    assert "| 1024 | 267,001 | 580,000/s: 0.46x, not yet | 18,000/s: 14.8x, ahead | 24.75 / 3.50 |" in out
    assert "| float64 | 1000 | 800,000 | 40,000/s: 20.0x, ahead | - / - |" in out
    assert "| Face depth solves | 1 | 9,000 | 40,000/s: 0.23x, not yet | 3.00 / 0.50 |" in out
    assert "Machine: not recorded (no environment block)." in out  # rollout, generic
    assert (
        "| jaxservo run | 24.12 (trace 6.25, lower 0.50, XLA 17.38); 12 compiles, 0 cache hits "
        "| 7.00 (trace 6.25, lower 0.50, XLA 0.25); 12 compiles, 12 cache hits | 34.12 / 17.00 |"
    ) in out
    assert (
        "| tune_grad | 60.00 (trace 6.25, lower 0.50, XLA 53.25); 12 compiles, 0 cache hits | 9.00 (trace 8.00, lower 0.50, XLA 0.50) | 70.00 / - |"
        in out
    )


def test_visp_table_shows_the_json_numbers(tmp_path):
    code, out, err = run([write(tmp_path, "bench_visp", visp_doc())])
    assert code == 0, err
    assert (
        "| free camera, 200 steps, true depths, solver if used, 2 chunk(s) at once | 4096 | 1,863,540 "
        "| 79,687/s: 23.4x, ahead | - | 4.50 / - |"
    ) in out
    assert (
        "| free camera, 200 steps, true depths, solver every frame, 1 chunk(s) at once | 4096 | 321,008"
        in out
    )
    assert "| - | 11,811/s: 34.0x, ahead | 4.50 / - |" in out
    assert "max \\|t_w_c\\| deviation 8.06e-15 m" in out
    assert "7.88e-02 m, max \\|v_c(0)\\| deviation 7.74e-01 (different estimators" in out
    bad = visp_doc()
    bad["jaxservo"][0]["depth_sources"] = "true"
    code, _, err = run([write(tmp_path, "bench_visp", bad)])
    assert code == 2 and "jaxservo[0].depth_sources" in err and len(err.strip().splitlines()) == 1


def test_latency_table_shows_the_json_numbers(tmp_path):
    doc = latency_doc()
    code, out, err = run([write(tmp_path, "latency", doc)])
    assert code == 0, err
    rows = [line for line in out.splitlines() if line.startswith(("| run ", "| refuse-run "))]
    assert rows == [
        "| run | jaxservo run | 46.25 | 15.50 | 99 / 41 | 9.12 / 2.50 / 27.38 | 8.75 / 2.25 / 1.12 | 0 / 58 | yes |",
        "| refuse-run |  | 0.88 (min 0.75) | 0.62, exit 1 | 0 / 0 | 0.00 / 0.00 / 0.00 | 0.00 / 0.00 / 0.00"
        " | 0 / 0 | no |",
    ]
    # Cell by cell: each is the JSON's number in the documented format.
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    cold, warm = doc["cases"][0]["cold"], doc["cases"][0]["warm"]
    assert cells[2] == st_mod.fmt_s(cold["wall_s"]) and cells[3] == st_mod.fmt_s(warm["wall_s"])
    assert cells[4] == f"{cold['compiles']} / {warm['compiles']}"
    for cell, r in ((cells[5], cold), (cells[6], warm)):
        assert [float(x) for x in cell.split(" / ")] == [
            float(st_mod.fmt_s(r[k])) for k in ("trace_s", "lower_s", "xla_s")
        ]
    assert cells[7] == f"{cold['cache_hits']} / {warm['cache_hits']}"
    assert "A wall time with a (min) is the median of the case's runs" in out
    assert "sources changed during refuse-run: cold and warm not comparable." in out
    machine = next(line for line in out.splitlines() if line.startswith("Machine:"))
    assert machine.startswith("Machine: Test CPU \\| 3 GHz (AVX-512), 2 cores")
    # The CPU's AVX-512 from its SIMD list where the block has no cpu_avx512.
    del doc["environment"]["cpu_avx512"]
    doc["environment"]["cpu_simd"] = ["sse4_2", "avx", "avx2", "fma"]
    code, out, err = run([write(tmp_path, "latency", doc)])
    assert code == 0, err
    assert "Machine: Test CPU \\| 3 GHz (no AVX-512), 2 cores" in out


def test_every_number_in_a_table_row_is_from_the_json(tmp_path):
    doc = servo_doc()
    code, out, _ = run([write(tmp_path, "bench_servo", doc)])
    assert code == 0
    allowed = {str(doc["steps"]), st_mod.fmt_rate(doc["numpy_steps_per_s"])}
    for r in doc["jaxservo"]:
        allowed |= {str(r["batch"]), st_mod.fmt_rate(r["steps_per_s"]), st_mod.fmt_s(r["compile_s"])}
        allowed.add(st_mod.fmt_ratio(r["ratio_vs_numpy"]).rstrip("x"))
    rows = [line for line in out.splitlines() if line.startswith("| free camera")]
    assert len(rows) == 2
    for line in rows:
        for tok in re.findall(r"\d[\d,]*(?:\.\d+)?", line):
            assert tok in allowed, (tok, line)


def test_unknown_keys_are_ignored(tmp_path):
    doc = servo_doc()
    doc["new_block"] = {"a": [1, {"b": None}]}
    doc["jaxservo"][0]["new_metric"] = "x"
    doc["environment"]["versions"]["another"] = "1.0"
    code, out, err = run([write(tmp_path, "bench_servo", doc)])
    assert code == 0, err
    assert "another 1.0" in out


def test_missing_files_are_skipped_with_a_note(tmp_path):
    present = write(tmp_path, "bench_servo", servo_doc())
    missing = tmp_path / "bench_face.json"
    code, out, err = run([present, missing])
    assert code == 0
    assert f"{missing}: not found, skipped" in err
    assert "bench_servo.json" in out and "bench_face" not in out
    code, out, err = run([missing])
    assert code == 2 and err.count("\n") == 2  # the note, then one error line
    assert err.splitlines()[-1].startswith("speed_table: error: ")


def test_the_environment_block_renders(tmp_path):
    bench_env = _load_module("_bench_env")
    start = bench_env.environment()
    env = bench_env.environment(started=start)
    assert env["load_avg"]["start"] == start["load_avg"]["start"] and env["cpu_count"] >= 1
    doc = servo_doc()
    doc["environment"] = json.loads(json.dumps(env))
    code, out, err = run([write(tmp_path, "bench_servo", doc)])
    assert code == 0, err
    machine = next(line for line in out.splitlines() if line.startswith("Machine:"))
    assert f"{env['cpu_count']} cores" in machine and f"jax {env['versions']['jax']}" in machine


README = (
    "# Title\r\n\r\nSome text with trailing spaces   \n\u00e9\u00e8 unicode\t\n"
    "## Accuracy and speed\n\nFirst paragraph.\n\n"
    f"{st_mod.START}\nold generated text | x |\n{st_mod.END}\n"
    "\n- the rest of the section, kept\n"
)


def test_readme_replacement_is_idempotent_and_keeps_the_rest(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_bytes(README.encode("utf-8"))
    src = write(tmp_path, "bench_depth", depth_doc())
    before, after = README.split(st_mod.START)[0], README.split(st_mod.END)[1]
    code, out, err = run([src, "--readme", readme])
    assert code == 0, err
    first = readme.read_bytes()
    assert first.startswith((before + st_mod.START).encode("utf-8"))
    assert first.endswith((st_mod.END + after).encode("utf-8"))
    assert b"old generated text" not in first
    assert out.strip().encode("utf-8") in first
    assert "updated" in err
    code, out2, err = run([src, "--readme", readme])
    assert code == 0 and out2 == out and "unchanged" in err
    assert readme.read_bytes() == first
    # The markers' content is all that changes when the results change.
    doc = depth_doc()
    doc["jaxservo"][0]["solves_per_s"] = 12345.0
    write(tmp_path, "bench_depth", doc)
    assert run([src, "--readme", readme])[0] == 0
    third = readme.read_bytes()
    assert b"12,345" in third and third != first
    assert third.startswith((before + st_mod.START).encode("utf-8"))
    assert third.endswith((st_mod.END + after).encode("utf-8"))


@pytest.mark.parametrize(
    "text",
    ["no markers\n", f"{st_mod.END}\n{st_mod.START}\n", f"{st_mod.START}\n{st_mod.START}\n{st_mod.END}\n"],
)
def test_readme_without_one_pair_of_markers_exits_2(tmp_path, text):
    readme = tmp_path / "README.md"
    readme.write_text(text, encoding="utf-8")
    code, _, err = run([write(tmp_path, "bench_servo", servo_doc()), "--readme", readme])
    assert code == 2 and err.count("\n") == 1 and str(readme) in err
    assert readme.read_text(encoding="utf-8") == text


@settings(max_examples=60, deadline=None)
@given(case=st.sampled_from(CASES), replace=st.sampled_from([None, "null", "wrong", "bool"]))
def test_missing_or_mistyped_required_field_exits_2_naming_it(case, replace):
    name, path = case
    doc = DOCS[name]()
    if replace is None:
        _delete(doc, path)
    else:
        x = doc
        for p in path[:-1]:
            x = x[p]
        wrong = 3 if isinstance(x[path[-1]], str) else "oops"
        x[path[-1]] = {"null": None, "wrong": wrong, "bool": True}[replace]
    with tempfile.TemporaryDirectory() as d:
        f = write(Path(d), name, doc)
        code, out, err = run([f])
    assert code == 2, (path, out)
    assert err.count("\n") == 1, err
    assert err.startswith("speed_table: error: ") and str(f) in err
    assert f"field '{_path_name(path)}'" in err, err


@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=200) | st.text(max_size=60).map(lambda s: s.encode("utf-8")))
def test_garbage_file_exits_2_with_one_line(data):
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "bench_servo.json"
        f.write_bytes(data)
        code, _, err = run([f])
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("speed_table: error: ") and str(f) in err


def test_invalid_json_message(tmp_path):
    f = tmp_path / "bench_depth.json"
    f.write_text('{"peers": ', encoding="utf-8")
    code, _, err = run([f])
    assert (
        code == 2
        and err == f"speed_table: error: {f}: not valid JSON (Expecting value at line 1 column 11)\n"
    )


# --------------------------------------------------------------------------- PoseLib


def _exact_problem(skew=0.0):
    K = np.array([[1200.0, skew, 640.0], [0.0, 1190.0, 512.0], [0.0, 0.0, 1.0]])
    p_o = np.array([[-0.01, 0.01, 0.0], [0.01, 0.01, 0.0], [0.01, -0.01, 0.0]])
    a, b = 0.4, -0.25
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    p_c = p_o @ (Rx @ Ry).T + np.array([0.012, -0.008, 0.37])
    uv = (p_c @ K.T)[:, :2] / p_c[:, 2:3]
    return p_o, uv, K, p_c[:, 2]


@pytest.mark.parametrize("skew", [0.0, 0.5])
def test_poselib_p3p_recovers_the_true_depths(skew):
    # poselib is in the test extra: this oracle runs in CI, it is not skipped.
    from jaxservo.baselines import opencv_p3p, poselib_p3p

    p_o, uv, K, z = _exact_problem(skew)
    sols = poselib_p3p(p_o, uv, K)
    assert sols.ndim == 2 and sols.shape[1] == 3 and 1 <= len(sols) <= 4
    nearest = lambda s: s[np.argmin(np.abs(s - z).max(axis=1))]  # noqa: E731
    np.testing.assert_allclose(nearest(sols), z, rtol=0, atol=1e-9)
    if skew == 0.0:  # OpenCV reads fx, fy, cx, cy only: the same problem needs no skew
        np.testing.assert_allclose(nearest(opencv_p3p(p_o, uv, K)), z, rtol=0, atol=1e-9)


def test_poselib_p3p_without_poselib_says_how_to_install(monkeypatch):
    from jaxservo.baselines import poselib_p3p

    monkeypatch.setitem(sys.modules, "poselib", None)
    p_o, uv, K, _ = _exact_problem()
    with pytest.raises(ImportError, match=r"pip install -e '\.\[bench\]'"):
        poselib_p3p(p_o, uv, K)
