"""Write docs/api.md from the docstrings of jaxservo's public API (``jaxservo.__all__``).

python docs/build_api.py          # rewrite docs/api.md
python docs/build_api.py --check  # exit 1 if docs/api.md is out of date (the tests run this)
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import sys
from pathlib import Path

import jaxservo

#: Module order and headings of the reference.
SECTIONS = (
    ("jaxservo.camera", "Camera model (paper section II-A)"),
    ("jaxservo.distortion", "Lens distortion (OpenCV's Brown-Conrady model)"),
    ("jaxservo.geometry", "Known object models"),
    ("jaxservo.transforms", "Rigid transforms"),
    ("jaxservo.sampling", "Random poses"),
    ("jaxservo.p3p", "P3P in closed form"),
    ("jaxservo.depth", "Depth from a known model (equations (17)-(19))"),
    ("jaxservo.ibvs", "The IBVS law (paper section II-B)"),
    ("jaxservo.vision_law", "The vision law of both simulators"),
    ("jaxservo.sim_camera", "The free-flying camera"),
    ("jaxservo.arm", "The eye-in-hand arm (paper section IV-C)"),
    ("jaxservo.joint_control", "The PI joint loop (Fig. 5)"),
    ("jaxservo.sim_arm", "The arm's closed loop in MJX"),
    ("jaxservo.scenario", "The paper's experiment (the main job)"),
    ("jaxservo.study", "Monte Carlo studies"),
    ("jaxservo.study_runner", "Running studies"),
    ("jaxservo.stats", "Summary statistics"),
    ("jaxservo.tune", "Gain tuning"),
    ("jaxservo.tune_runner", "Running a tuning"),
    ("jaxservo.render", "Rendering"),
    ("jaxservo.scene", "Scenes with a calibration board"),
    ("jaxservo.calibrate", "Camera and hand-eye calibration"),
    ("jaxservo.sensor", "The camera sensor (noise, blur, gamma, JPEG)"),
    ("jaxservo.synthetic", "Synthetic images (the detector's oracle)"),
    ("jaxservo.detect", "Vertex detection"),
    ("jaxservo.fiducial", "Fiducial targets (ArUco, AprilTag)"),
    ("jaxservo.vision", "Images in the loop (paper section IV-B)"),
    ("jaxservo.config", "Configuration"),
    ("jaxservo.runtime", "Process setup"),
)
#: The configs' modules (importable without JAX), each in the section of the
#: module that runs its configs (and re-exports them).
CONFIG_SECTIONS = {
    "jaxservo.lens_config": "jaxservo.distortion",
    "jaxservo.scenario_config": "jaxservo.scenario",
    "jaxservo.study_config": "jaxservo.study",
    "jaxservo.study_folder": "jaxservo.study_runner",
    "jaxservo.tune_config": "jaxservo.tune",
    "jaxservo.board_config": "jaxservo.scene",
    "jaxservo.calibrate_config": "jaxservo.calibrate",
    "jaxservo.sensor_config": "jaxservo.sensor",
    "jaxservo.detect_config": "jaxservo.detect",
    "jaxservo.fiducial_config": "jaxservo.fiducial",
    "jaxservo.vision_config": "jaxservo.vision",
}


def _signature(name: str, obj) -> str:
    if dataclasses.is_dataclass(
        obj
    ):  # configs: field names (their defaults are in the docstring or the YAML)
        return f"{name}({', '.join(f.name for f in dataclasses.fields(obj))})"
    if inspect.isclass(obj) and issubclass(obj, tuple) and hasattr(obj, "_fields"):
        return f"{name}({', '.join(obj._fields)})"
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return name
    # annotations are strings (from __future__ import annotations): show them bare
    params = [
        p.replace(annotation=p.annotation.strip("'\"")) if isinstance(p.annotation, str) else p
        for p in sig.parameters.values()
    ]
    ret = sig.return_annotation
    sig = str(
        sig.replace(parameters=params, return_annotation=ret.strip("'\"") if isinstance(ret, str) else ret)
    )
    sig = re.sub(r": '([^']*)'", r": \1", sig)
    sig = re.sub(r"-> '([^']*)'", r"-> \1", sig)
    sig = re.sub(r"<function (\S+) at 0x[0-9a-f]+>", r"\1", sig)  # no addresses
    sig = re.sub(r" at 0x[0-9a-f]+", "", sig)
    sig = re.sub(r"<module '([^']+)' from '[^']*'>", r"\1", sig)  # no install paths
    return f"{name}{sig}"


def _kind(obj) -> str:
    if inspect.isclass(obj):
        return "class"
    if callable(obj):
        return "function"
    return "constant"


def build() -> str:
    by_module: dict[str, list[str]] = {}
    homes: dict[str, set[str]] = {}  # section module -> the modules of its names
    for name in jaxservo.__all__:
        obj = getattr(jaxservo, name)
        home = getattr(obj, "__module__", None) if (inspect.isclass(obj) or callable(obj)) else None
        mod = CONFIG_SECTIONS.get(home, home)
        by_module.setdefault(mod or "constants", []).append(name)
        homes.setdefault(mod or "constants", set()).add(home)
    known = {m for m, _ in SECTIONS}
    missing = sorted(set(by_module) - known - {"constants"})
    if missing:
        raise SystemExit(f"docs/build_api.py: add a section for {missing}")
    out = [
        "# API reference",
        "",
        "Generated from the docstrings by `python docs/build_api.py` (the tests check that it is",
        "current). Frames, units and pixel conventions: [conventions.md](conventions.md).",
        "Everything below is importable as `jaxservo.NAME` (`import jaxservo as js`).",
        "",
    ]
    for mod, title in SECTIONS:
        names = by_module.get(mod, [])
        if not names:
            continue
        held = ", ".join(f"`{m}`" for m in sorted(homes[mod], key=lambda m: (m != mod, m)))
        out += [f"## {title}", "", held, ""]
        for name in sorted(names, key=lambda n: (not inspect.isclass(getattr(jaxservo, n)), n.lower())):
            obj = getattr(jaxservo, name)
            doc = inspect.getdoc(obj) or ""
            out += [f"### `{name}`", "", f"{_kind(obj)} `{_signature(name, obj)}`", "", doc, ""]
    consts = by_module.get("constants", [])
    if consts:
        out += ["## Constants", ""]
        for name in sorted(consts):
            out += [f"- `{name}` = `{getattr(jaxservo, name)!r}`"]
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def main(argv: list[str]) -> int:
    path = Path(__file__).with_name("api.md")
    text = build()
    if "--check" in argv:
        if not path.exists() or path.read_text() != text:
            print(f"{path} is out of date: run python docs/build_api.py", file=sys.stderr)
            return 1
        return 0
    path.write_text(text)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
