"""A restricted unpickler: a map file may rebuild data, never run code.

Only the globals that a saved ConceptGraphs map really contains are admitted:
builtin containers and scalars, numpy arrays/dtypes/scalars, `uuid.UUID`,
pathlib paths and omegaconf containers (the `main` layout stores its cfg as a
DictConfig). Anything else (``os.system``, ``builtins.eval``, torch storages,
...) raises `UnsafeMapError` naming the file and the refused global.

A map decides nothing but its own data: setting state (`BUILD`) on anything that is not a
plain instance (a class, a function, a module) is refused, so a map cannot rewrite an admitted
class for the rest of the run (the pure-Python unpickler is used for that reason: its
`BUILD` step can be checked).

What an admitted type builds must come out whole: after loading, every value is walked
(`check_loaded`): a value of a type outside the list (a protocol-5 `memoryview`, ...) is refused,
and every path, UUID and omegaconf container must copy and print (one rebuilt through
`copyreg._reconstructor` without its state passes the unpickler but is half-built). A map cannot
allocate more than its byte budget either: a `BYTEARRAY8` length, `bytes(n)` / `bytearray(n)`,
an array shape or a container of a `range` larger than what is left of the budget is refused
before anything is allocated.
"""

from __future__ import annotations

import copy
import io
import pickle
import types
import typing
import uuid
from collections import OrderedDict, defaultdict
from pathlib import Path, PurePath

import numpy as np

from ..errors import InputError, UnsafeMapError

_ALLOWED: dict[str, set[str]] = {
    "builtins": {
        "dict", "list", "tuple", "set", "frozenset", "int", "float", "complex",
        "str", "bytes", "bytearray", "bool", "slice", "range", "object",
    },
    "__builtin__": {"dict", "list", "tuple", "set", "frozenset", "int", "long", "float",
                    "complex", "str", "unicode", "bytes", "bytearray", "bool", "object"},
    "copyreg": {"_reconstructor"},
    "copy_reg": {"_reconstructor"},
    "_codecs": {"encode"},
    "collections": {"OrderedDict", "defaultdict"},
    "uuid": {"UUID", "SafeUUID"},
    "pathlib": {"Path", "PosixPath", "WindowsPath", "PurePath", "PurePosixPath", "PureWindowsPath"},
    "typing": {"Any"},
    "numpy": {"ndarray", "dtype", "bool_", "float16", "float32", "float64", "int8", "int16",
              "int32", "int64", "uint8", "uint16", "uint32", "uint64"},
    "numpy.core.multiarray": {"_reconstruct", "scalar"},
    "numpy._core.multiarray": {"_reconstruct", "scalar"},
    "numpy.core.numeric": {"_frombuffer"},
    "numpy._core.numeric": {"_frombuffer"},
    "omegaconf.dictconfig": {"DictConfig"},
    "omegaconf.listconfig": {"ListConfig"},
    "omegaconf.base": {"Metadata", "ContainerMetadata"},
    "omegaconf.nodes": {"AnyNode", "StringNode", "IntegerNode", "FloatNode", "BooleanNode",
                        "PathNode", "BytesNode"},
}
# numpy >= 2 pickles dtypes of some kinds through numpy.dtypes.<Kind>DType classes
_ALLOWED_PREFIX_CLASSES = {"numpy.dtypes": "DType"}

_HINTS = {
    "torch": "torch tensors must be saved as numpy arrays (ConceptGraphs' to_serializable does this)",
    "open3d": "open3d geometries must be saved as numpy arrays (pcd_np, bbox_np)",
}


class _RestrictedUnpickler(pickle._Unpickler):
    def __init__(self, fh, source: Path | None, budget=None):
        super().__init__(fh)
        self._source = source
        self._budget = budget            # () -> bytes a map may still allocate, or None: no limit
        self.dispatch = dict(pickle._Unpickler.dispatch)
        self.dispatch[pickle.BUILD[0]] = _RestrictedUnpickler.load_build
        self.dispatch[pickle.REDUCE[0]] = _RestrictedUnpickler.load_reduce
        self.dispatch[pickle.NEWOBJ[0]] = _RestrictedUnpickler.load_newobj
        self.dispatch[pickle.NEWOBJ_EX[0]] = _RestrictedUnpickler.load_newobj_ex
        self.dispatch[pickle.BYTEARRAY8[0]] = _RestrictedUnpickler.load_bytearray8
        for op in (pickle.NEXT_BUFFER, pickle.READONLY_BUFFER):
            self.dispatch[op[0]] = _RestrictedUnpickler.load_buffer_op

    def load_build(self):
        target = self.stack[-2] if len(self.stack) >= 2 else None   # [-1] is the state
        if isinstance(target, (type, types.FunctionType, types.BuiltinFunctionType, types.ModuleType)):
            raise UnsafeMapError(self._source, f"refused to set state on {type(target).__name__} "
                                               f"'{getattr(target, '__qualname__', target)}': a map may only "
                                               "rebuild data, not change classes or functions")
        return pickle._Unpickler.load_build(self)

    # -- allocation sizes a map asks for, checked against the budget before allocating ------------
    def _allow(self, n: int, what: str) -> None:
        left = self._budget() if self._budget is not None else None
        if left is not None and n > left:
            raise InputError(self._source, f"{what} asks for {n} bytes, more than the map's byte limit leaves "
                                           f"({left}); if the map is really that large, raise max_map_bytes")

    def _check_call(self, func, args) -> None:
        if not isinstance(args, tuple):
            return
        if func in (bytes, bytearray) and args and isinstance(args[0], int) and not isinstance(args[0], bool):
            self._allow(args[0], f"{func.__name__}({args[0]})")
        for a in args:
            if isinstance(a, range):
                self._allow(8 * len(a), f"a container of range({a.start}, {a.stop}, {a.step})")
        shape, dtype = None, None
        if func is np.ndarray and args:
            shape, dtype = args[0], args[1] if len(args) > 1 else np.float64
        elif getattr(func, "__name__", "") == "_reconstruct" and len(args) >= 3:
            shape, dtype = args[1], args[2]
        if shape is not None:
            try:
                dims = [int(shape)] if isinstance(shape, int) else [int(d) for d in shape]
                itemsize = np.dtype(dtype).itemsize
            except Exception:  # noqa: BLE001 - numpy refuses it itself
                return
            n = itemsize
            for d in dims:
                n *= max(d, 0)
            self._allow(n, f"an array of shape {tuple(dims)}")

    def load_reduce(self):
        self._check_call(self.stack[-2], self.stack[-1])
        return pickle._Unpickler.load_reduce(self)

    def load_newobj(self):
        self._check_call(self.stack[-2], self.stack[-1])
        return pickle._Unpickler.load_newobj(self)

    def load_newobj_ex(self):
        self._check_call(self.stack[-3], self.stack[-2])
        return pickle._Unpickler.load_newobj_ex(self)

    def load_bytearray8(self):
        head = self.read(8)
        if len(head) != 8:
            raise pickle.UnpicklingError("pickle data was truncated")
        n = int.from_bytes(head, "little")
        self._allow(n, f"a BYTEARRAY8 of {n} bytes")
        b = bytearray(n)
        self.readinto(b)
        self.append(b)

    def load_buffer_op(self):
        raise UnsafeMapError(self._source, "refused protocol-5 buffer opcodes (NEXT_BUFFER / READONLY_BUFFER): "
                                           "a saved map never holds out-of-band or read-only buffers")

    def find_class(self, module: str, name: str):
        allowed = _ALLOWED.get(module)
        ok = allowed is not None and name in allowed
        suffix = _ALLOWED_PREFIX_CLASSES.get(module)
        if suffix is not None and name.endswith(suffix) and name.isidentifier():
            ok = True
        if not ok:
            hint = next((h for k, h in _HINTS.items() if module.split(".")[0] == k), None)
            msg = f"refused to unpickle '{module}.{name}': a ConceptGraphs map never holds it"
            if hint:
                msg += f" ({hint})"
            raise UnsafeMapError(self._source, msg)
        return super().find_class(module, name)


# values that are whole by construction (no state to miss)
_ATOMS = (type(None), bool, int, float, complex, str, bytes, bytearray, slice, range, np.generic, np.dtype,
          type, types.FunctionType, types.BuiltinFunctionType, uuid.SafeUUID)
_CONTAINERS = (dict, list, tuple, set, frozenset)


def _omegaconf_types() -> tuple:
    try:
        from omegaconf import Container, Node
        from omegaconf.base import Metadata
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        return ()
    return Container, Node, Metadata


def check_loaded(data, source: Path | None = None, max_depth: int = 64) -> None:
    """Every value of a loaded pickle is of an admitted type and whole; containers are at most
    `max_depth` levels deep. Raises InputError (UnsafeMapError for a type outside the list)."""
    whole = (uuid.UUID, PurePath) + _omegaconf_types()
    stack, seen = [(data, 0)], set()
    while stack:
        value, depth = stack.pop()
        if depth > max_depth:
            raise InputError(source, f"containers nested more than {max_depth} levels deep: not a ConceptGraphs map")
        if isinstance(value, _CONTAINERS) or (isinstance(value, np.ndarray) and value.dtype.hasobject):
            if id(value) in seen:
                continue
            seen.add(id(value))
            if isinstance(value, dict):
                items = list(value.keys()) + list(value.values())
                if isinstance(value, defaultdict):
                    items.append(value.default_factory)
            elif isinstance(value, np.ndarray):
                items = value.ravel().tolist()
            else:
                items = value
            stack.extend((v, depth + 1) for v in items)
            if type(value) not in _CONTAINERS + (OrderedDict, defaultdict, np.ndarray):
                raise UnsafeMapError(source, f"refused a {type(value).__name__}: not an admitted container")
        elif isinstance(value, np.ndarray):
            if type(value) is not np.ndarray:
                raise UnsafeMapError(source, f"refused a {type(value).__name__}: not a plain numpy array")
        elif isinstance(value, whole):
            try:
                copy.deepcopy(value)
                str(value)
            except Exception as exc:  # noqa: BLE001 - a half-built instance fails in its own way
                raise InputError(source, f"a {type(value).__name__} in the map is half-built ({type(exc).__name__}: "
                                         f"{exc}): rebuilt without its state, it cannot be used") from None
        elif not isinstance(value, _ATOMS) and type(value) is not object and value is not typing.Any:
            raise UnsafeMapError(source, f"refused a {type(value).__name__} value: a ConceptGraphs map never holds it")


def safe_load(fh, source: str | Path | None = None, budget=None):
    """Unpickle from the binary file `fh` with the restricted type list, then check that every
    value came out whole (`check_loaded`); `source` names the file in errors; `budget`, when
    given, returns how many bytes the map may still allocate."""
    src = None if source is None else Path(source)
    data = _RestrictedUnpickler(fh, src, budget).load()
    check_loaded(data, src)
    return data


def safe_loads(data: bytes, source: str | Path | None = None):
    """Unpickle `data` with the restricted type list; `source` names the file in errors."""
    return safe_load(io.BytesIO(data), source)
