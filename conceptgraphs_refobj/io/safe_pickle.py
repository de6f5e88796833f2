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
"""

from __future__ import annotations

import io
import pickle
import types
from pathlib import Path

from ..errors import UnsafeMapError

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
    def __init__(self, fh, source: Path | None):
        super().__init__(fh)
        self._source = source
        self.dispatch = dict(pickle._Unpickler.dispatch)
        self.dispatch[pickle.BUILD[0]] = _RestrictedUnpickler.load_build

    def load_build(self):
        target = self.stack[-2] if len(self.stack) >= 2 else None   # [-1] is the state
        if isinstance(target, (type, types.FunctionType, types.BuiltinFunctionType, types.ModuleType)):
            raise UnsafeMapError(self._source, f"refused to set state on {type(target).__name__} "
                                               f"'{getattr(target, '__qualname__', target)}': a map may only "
                                               "rebuild data, not change classes or functions")
        return pickle._Unpickler.load_build(self)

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


def safe_loads(data: bytes, source: str | Path | None = None):
    """Unpickle `data` with the restricted type list; `source` names the file in errors."""
    return _RestrictedUnpickler(io.BytesIO(data), None if source is None else Path(source)).load()
