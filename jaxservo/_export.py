"""Traced programs kept next to the persistent compilation cache (private).

A warm process should not trace again what an earlier one traced for the same
static settings: :func:`kept_program` compiles a function through a
``jax.export`` of it kept in ``<cache>/jaxservo_export/`` (StableHLO, the
output tree as a restricted JSON), and XLA's executable comes from the
persistent compilation cache. ``jaxservo run``'s setup and rollout and the
tuning gradient go through it (docs/scale.md).
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import importlib
import json
import os
import struct
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from jaxservo._checked import machine, package_digest


def _export_path(kind: str, parts: tuple) -> Path | None:
    """Where :func:`kept_program` keeps a traced program: in the persistent
    compilation cache's folder (None when none is configured), named by a hash of
    ``parts`` (their reprs), this package's files
    (:func:`jaxservo._checked.package_digest`), the entry format, the
    versions of JAX, jaxlib and MuJoCo and the JAX options that change tracing."""
    root = jax.config.jax_compilation_cache_dir
    if not root:
        return None
    import jaxlib
    import mujoco

    h = hashlib.sha256(_EXPORT_MAGIC)
    h.update(package_digest())
    opts = sorted((k, repr(v)) for k, v in jax.config.values.items() if "cache" not in k and "log" not in k)
    h.update(repr((jax.__version__, jaxlib.__version__, mujoco.__version__, opts)).encode())
    for part in parts:
        h.update(part if isinstance(part, bytes) else repr(part).encode())
    return Path(root).expanduser() / "jaxservo_export" / f"{kind}-{h.hexdigest()[:32]}.jxe"


#: The first bytes of an entry of :func:`kept_program` (its format's version).
_EXPORT_MAGIC = b"jaxservo-export 2\n"
#: After the magic: the lengths of the tree's JSON and of the serialized program.
_EXPORT_LENGTHS = struct.Struct("<QQ")


def _type_name(t: type) -> str:
    return f"{t.__module__}:{t.__qualname__}"


def _is_namedtuple(t: type) -> bool:
    return issubclass(t, tuple) and hasattr(t, "_fields")


def _meta_json(x):
    """A custom node's static data as JSON: scalars and tuples of them only."""
    if x is None or (type(x) in (bool, int, float, str)):
        return x
    if type(x) is tuple:
        return [_meta_json(y) for y in x]
    raise TypeError(f"not a JSON scalar or tuple: {type(x)}")


def _meta_key(x):
    """A custom node's static data as JSON for a cache key (never decoded): also
    enums, bytes and NumPy arrays (by hash), wrapped ones too (MJX's static arrays)."""
    if isinstance(x, enum.Enum):
        return [_type_name(type(x)), _meta_key(x.value)]
    if x is None or isinstance(x, bool | int | float | str):
        return x
    if isinstance(x, bytes):
        return ["bytes", hashlib.sha256(x).hexdigest()]
    if isinstance(x, tuple | list):
        return [type(x).__name__, [_meta_key(y) for y in x]]
    a = getattr(x, "array", x)
    if isinstance(a, np.ndarray | np.generic) and a.dtype.kind not in "OV":
        a = np.ascontiguousarray(a)
        return ["array", a.dtype.str, a.shape, hashlib.sha256(a.tobytes()).hexdigest()]
    raise TypeError(f"no cache key for {type(x)}")


def _tree_json(treedef, meta: Callable = _meta_json):
    """``treedef`` as JSON: ``"*"`` a leaf, null a None; otherwise ``{"kind":
    tuple | list | dict | namedtuple | custom, "type": "module:qualname" (the last
    two), "keys" (dict), "meta": the static data (custom, by ``meta``), "children"}``."""
    nd = treedef.node_data()
    if nd is None:
        return "*"
    t, data = nd
    if t is type(None):
        return None
    node: dict = {"kind": t.__name__}
    if t is dict:
        if not all(type(k) is str for k in data):
            raise TypeError("dict keys other than strings")
        node["keys"] = list(data)
    elif t not in (tuple, list):
        node["kind"] = "namedtuple" if _is_namedtuple(t) else "custom"
        node["type"] = _type_name(t)
        if node["kind"] == "custom":
            node["meta"] = meta(data)
    node["children"] = [_tree_json(c, meta) for c in treedef.children()]
    return node


def _jaxservo_type(name: str, kind: str) -> type:
    """The type ``module:qualname`` of a tree's node: a NamedTuple (``kind``
    namedtuple) or a registered dataclass (custom) defined in a ``jaxservo``
    module; anything else raises."""
    module, _, qualname = name.partition(":")
    parts = module.split(".")
    if parts[0] != "jaxservo" or not all(p.isidentifier() and not p.startswith("__") for p in parts):
        raise TypeError(f"not a jaxservo type: {name!r}")
    t = sys.modules.get(module) or importlib.import_module(module)
    for p in qualname.split("."):
        if not p.isidentifier():
            raise TypeError(f"not a jaxservo type: {name!r}")
        t = getattr(t, p)
    ok = _is_namedtuple(t) if kind == "namedtuple" else dataclasses.is_dataclass(t)
    if not (isinstance(t, type) and ok and _type_name(t) == name):
        raise TypeError(f"not a jaxservo {kind}: {name!r}")
    return t


def _tree_from_json(node):
    """The treedef of :func:`_tree_json`'s ``node``; nodes other than builtin
    tuples, lists, dicts, None and :func:`_jaxservo_type`'s types raise."""
    if node == "*":
        return jax.tree.structure(0)
    if node is None:
        return jax.tree.structure(None)
    kind = node["kind"]
    kids = [_tree_from_json(c) for c in node["children"]]
    if kind in ("tuple", "list"):
        nd = (tuple if kind == "tuple" else list), None
    elif kind == "dict":
        keys = node["keys"]
        if not (all(type(k) is str for k in keys) and len(keys) == len(kids)):
            raise TypeError("bad dict node")
        nd = dict, keys
    elif kind in ("namedtuple", "custom"):
        t = _jaxservo_type(node["type"], kind)
        tup = lambda x: tuple(map(tup, x)) if type(x) is list else x  # noqa: E731
        nd = t, (None if kind == "namedtuple" else tup(node["meta"]))
    else:
        raise TypeError(f"bad node kind {kind!r}")
    treedef = jax.tree_util.PyTreeDef.from_node_data_and_children(jax.tree_util.default_registry, nd, kids)
    if _tree_json(treedef) != node:
        raise TypeError("a tree that does not encode back to its JSON")
    return treedef


def _write_entry(path: Path, magic: bytes, tree, payload: bytes) -> None:
    """Write a kept file (atomically: a temporary file renamed): ``magic``, the
    lengths of the tree's JSON and of ``payload``, the sha256 of both, then both.
    ``tree``: a treedef, written as :func:`_tree_json`."""
    tree_json = json.dumps(_tree_json(tree), separators=(",", ":")).encode()
    body = tree_json + bytes(payload)
    header = magic + _EXPORT_LENGTHS.pack(len(tree_json), len(payload)) + hashlib.sha256(body).digest()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(header + body)
    tmp.replace(path)


def _read_entry(path: Path, magic: bytes):
    """``(treedef, payload)`` of a file of :func:`_write_entry` with ``magic``; a
    file that is not one (corrupt, truncated, foreign) raises."""
    data = path.read_bytes()
    n0, n1 = len(magic), len(magic) + _EXPORT_LENGTHS.size
    if not data.startswith(magic) or len(data) < n1 + 32:
        raise ValueError("not a kept file")
    n_tree, n_payload = _EXPORT_LENGTHS.unpack(data[n0:n1])
    digest, body = data[n1 : n1 + 32], data[n1 + 32 :]
    if len(body) != n_tree + n_payload or hashlib.sha256(body).digest() != digest:
        raise ValueError("a corrupt kept file")
    return _tree_from_json(json.loads(body[:n_tree].decode())), body[n_tree:]


def _read_export(path: Path):
    """``(Exported, output treedef)`` of an entry of :func:`kept_program`;
    a file that is not one (corrupt, truncated, foreign) raises."""
    out_tree, blob = _read_entry(path, _EXPORT_MAGIC)
    return jax.export.deserialize(bytearray(blob)), out_tree


#: The programs :func:`kept_program` compiled in this process, by file and by
#: the devices of the arguments (one executable per device).
_KEPT: dict[Path, dict[tuple, tuple]] = {}
#: One lock per entry of :data:`_KEPT`: threads compile each program once.
_LOCKS: dict[Path, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _aval(x) -> tuple:
    """``(shape, dtype name)`` of a leaf (an array's own dtype: ``np.result_type``
    of a JAX array warns)."""
    return np.shape(x), str(x.dtype if hasattr(x, "dtype") else np.result_type(x))


def _raw(leaves: list) -> tuple[list, list]:
    """The leaves with PRNG key arrays as their key data, and each key's impl (None: not a key)."""
    impls = [jax.random.key_impl(x) if _is_key(x) else None for x in leaves]
    return [jax.random.key_data(x) if i is not None else x for x, i in zip(leaves, impls, strict=True)], impls


def _wrapped(xs: list, impls: list) -> list:
    """The inverse of :func:`_raw`: key data wrapped again as keys where ``impls`` names one."""
    return [x if i is None else jax.random.wrap_key_data(x, impl=i) for x, i in zip(xs, impls, strict=True)]


def _devices(raw: list) -> tuple:
    """The ids of the devices the committed JAX arrays among ``raw`` live on
    (empty: host values, placed on the default device)."""
    ids = set()
    for x in raw:
        if isinstance(x, jax.Array) and getattr(x, "committed", False):
            ids.update(d.id for d in x.devices())
    return tuple(sorted(ids))


def _kept_key(kind: str, args: tuple, parts: tuple):
    """``(entry path or None, raw leaves, key impls, avals, treedef)`` of
    :func:`kept_program`'s program for ``args``."""
    leaves, treedef = jax.tree.flatten(args)
    raw, impls = _raw(leaves)
    avals = [_aval(x) for x in raw]
    in_key = json.dumps(_tree_json(treedef, _meta_key), sort_keys=True)
    return _export_path(kind, (in_key, avals, [str(i) for i in impls], *parts)), raw, impls, avals, treedef


def kept_program(kind: str, fun: Callable, args: tuple, parts: tuple) -> Callable[..., object] | None:
    """``fun`` compiled for arguments shaped as ``args``, as ``call(*args) ->
    fun(*args)`` (``call()``: on ``args`` themselves), through a traced program
    kept in the persistent compilation cache's folder; None when no cache is
    configured, or on any failure (the caller then runs its jitted function).

    The first process traces and lowers ``fun`` on the arguments' leaves
    (``jax.export``, flat in and out; PRNG keys as their key data) and writes
    one file, named (:func:`_export_path`) by ``kind``, ``parts`` (the static
    settings: every value ``fun`` closes over that shapes the program), the
    arguments' tree (:func:`_tree_json`, static arrays by hash), shapes and key
    impls: a checksummed header, the output tree as JSON and the serialized
    program (StableHLO and array shapes). Later processes load it and skip
    tracing and lowering (most of a warm start); XLA's executable comes from
    the compilation cache. Loading runs no Python code from the file: only the
    arrays' program, and a tree of builtin tuples, lists, dicts, None and
    ``jaxservo``'s NamedTuples and dataclasses (:func:`_tree_from_json`); an
    entry failing a check is deleted and ignored. Every process runs the
    deserialized program, so the results are the same. ``call`` raises
    ``ValueError`` for arguments of another tree, shapes or dtypes."""
    try:
        path, raw, impls, avals, treedef = _kept_key(kind, args, parts)
        if path is None:
            return None
        devices = _devices(raw)
        with _lock(path):  # a second thread asking for the same program waits for the first's
            compiled = _KEPT.setdefault(path, {})
            if devices not in compiled:  # not compiled in this process for these devices yet
                compiled[devices] = _compile(path, fun, raw, impls, treedef)
    except Exception:  # noqa: BLE001 (no cache, or a stale or unreadable entry: the caller's jit)
        return None
    c, out_tree = compiled[devices]

    def call(*new):
        xs = raw
        if new:
            flat, tree = jax.tree.flatten(new)
            xs, new_impls = _raw(flat)
            same = [_aval(x) for x in xs] == avals and new_impls == impls
            if tree != treedef or not same:
                raise ValueError(f"{kind}: arguments of another tree or shapes than the kept program's")
        return jax.tree.unflatten(out_tree, c(*xs))

    call.path, call.devices = path, devices  # the entry (one per program) and its executable's devices
    return call


def _lock(path: Path) -> threading.Lock:
    """The lock of the entry at ``path`` (one per entry and process)."""
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(path, threading.Lock())


def _trace_entry(path: Path, fun: Callable, raw: list, impls: list, treedef) -> tuple:
    """Trace and lower ``fun`` on the arguments' leaves (``jax.export``), write the
    entry at ``path``; returns ``(exported, output treedef)``."""
    box = {}

    def flat(*xs):
        ys, box["tree"] = jax.tree.flatten(fun(*jax.tree.unflatten(treedef, _wrapped(xs, impls))))
        return ys

    specs = [jax.ShapeDtypeStruct(*_aval(x)) for x in raw]
    blob = jax.export.export(jax.jit(flat))(*specs).serialize()
    _write_entry(path, _EXPORT_MAGIC, box["tree"], blob)
    return jax.export.deserialize(blob), box["tree"]


def _compile(path: Path, fun: Callable, raw: list, impls: list, treedef) -> tuple:
    """``(executable, output treedef)`` of the entry at ``path``: loaded, or traced
    and written first; an unreadable entry is deleted (and raises)."""
    if path.is_file():
        try:
            exported, out_tree = _read_export(path)
        except Exception:
            path.unlink(missing_ok=True)  # the next process writes it again
            raise
    else:
        exported, out_tree = _trace_entry(path, fun, raw, impls, treedef)
    if len(exported.out_avals) != out_tree.num_leaves:
        raise ValueError("an output tree that does not match the program")
    return jax.jit(exported.call).lower(*raw).compile(), out_tree


#: The first bytes of a file of :func:`kept_outputs` (its format's version).
_OUTPUTS_MAGIC = b"jaxservo-outputs 1\n"


def kept_outputs(kind: str, fun: Callable, args: tuple, parts: tuple):
    """``fun(*args)`` as NumPy arrays, remembered next to its kept program
    (:func:`kept_program`): for a small program whose results a later process
    needs again (``jaxservo run``'s setup: the inverse kinematics of the
    config's poses), so that it loads neither the program nor its executable.
    None when nothing can be kept (the caller then runs its jitted function).

    The file is named by the kept program's entry, the values of every argument
    (their bytes) and the CPU (:func:`jaxservo._checked.machine`: results may
    differ in the last bits between CPUs); it holds a checksummed header, the
    output tree as restricted JSON (:func:`_tree_from_json`) and the arrays as
    an ``.npz`` read without pickle. Written once by the process that computed
    the values, from the kept program's own results; a file failing a check is
    deleted and the values computed again."""
    try:
        path, raw, impls, _, _ = _kept_key(kind, args, parts)
        if path is None:
            return None
        h = hashlib.sha256(_OUTPUTS_MAGIC + machine().encode())
        for x in raw:
            a = np.ascontiguousarray(np.asarray(x))
            h.update(repr((a.dtype.str, a.shape)).encode() + a.tobytes())
        out_path = path.with_name(f"{path.stem}-{h.hexdigest()[:32]}.out")
    except Exception:  # noqa: BLE001 (no cache or no key: the caller's jit)
        return None
    if out_path.is_file():
        try:
            return _read_outputs(out_path)
        except Exception:  # noqa: BLE001 (corrupt, truncated, foreign)
            out_path.unlink(missing_ok=True)
    run = kept_program(kind, fun, args, parts)
    if run is None:
        return None
    out = jax.device_get(run())
    try:
        _write_outputs(out_path, out)
    except Exception:  # noqa: BLE001 (an unwritable cache: computed again next time)
        pass
    return out


def _write_outputs(path: Path, out) -> None:
    import io

    leaves, treedef = jax.tree.flatten(out)
    buf = io.BytesIO()
    np.savez(buf, **{f"a{i}": np.asarray(x) for i, x in enumerate(leaves)})
    _write_entry(path, _OUTPUTS_MAGIC, treedef, buf.getvalue())


def _read_outputs(path: Path):
    """The tree of NumPy arrays of a file of :func:`kept_outputs`; anything else raises."""
    import io

    treedef, arrays = _read_entry(path, _OUTPUTS_MAGIC)
    with np.load(io.BytesIO(arrays), allow_pickle=False) as z:
        if sorted(z.files) != sorted(f"a{i}" for i in range(treedef.num_leaves)):
            raise ValueError("arrays that do not match the tree")
        leaves = [z[f"a{i}"] for i in range(treedef.num_leaves)]
    return jax.tree.unflatten(treedef, leaves)


class KeptJit:
    """``jax.jit(fun)`` whose programs go through :func:`kept_program` (``kind``,
    ``parts``): called like the jit, it traces ``fun`` only where no earlier
    process kept it, and falls back to the jit where nothing can be kept
    (always with ``keep=False``: a function whose code the key cannot name).
    :meth:`prepare` compiles without running. ``_cache_size()``: the programs
    it has run or prepared (kept or jitted)."""

    def __init__(self, kind: str, fun: Callable, parts: tuple, *, keep: bool = True):
        self.kind, self.fun, self.parts, self.keep = kind, fun, parts, keep
        self._jit = jax.jit(fun)
        self._kept: set = set()
        self._lowered: dict = {}

    def __call__(self, *args):
        return self.prepare(*args)(*args)

    def prepare(self, *args) -> Callable:
        """The program of ``fun`` for arguments shaped as ``args``, compiled (or
        loaded), as a function of such arguments; nothing runs."""
        run = kept_program(self.kind, self.fun, args, self.parts) if self.keep else None
        if run is not None:
            self._kept.add((run.path, run.devices))
            return run
        leaves, treedef = jax.tree.flatten(args)
        key = (treedef, tuple(_aval(x) for x in leaves))
        if key not in self._lowered:
            self._lowered[key] = self._jit.lower(*args).compile()
        return self._lowered[key]

    def _cache_size(self) -> int:
        return len(self._kept) + len(self._lowered)
