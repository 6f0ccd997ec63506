"""Reading a torch ``.pt`` file without executing anything in it: :func:`read_payload`.

Files are read with a restricted unpickler over torch's zip container (Python's ``zipfile``):
every global the pickle names is looked up in an allowlist (:data:`ALLOWED_GLOBALS`); upstream
YOLOv5's model classes (``models.yolo.DetectionModel``, ``models.common.C3``, ..., also under the
``yolov5.`` prefix of the PyPI packaging) and torch's ``nn`` modules map to :class:`Inert`
stand-ins that only record their pickled state; tensors are rebuilt from the archive's storage
records by our own code; plain containers and numpy arrays are allowed. Any other global
(``os.system``, ``builtins.eval``, ``subprocess.Popen``, ...) stops the load with a one-line
:class:`~earlap.errors.UserError` naming it, before anything it refers to can be called. What the
payload means (a project checkpoint, an upstream one, a state_dict) is :mod:`models.checkpoint`'s.
"""

from __future__ import annotations

import _compat_pickle
import collections
import dataclasses
import io
import pathlib
import pickle
import types
import zipfile
from typing import Any

import numpy as np
import torch

from earlap.errors import UserError

# ----------------------------------------------------------------------------------- allowlist

# Upstream YOLOv5's classes that may appear in a pickled model. The ones our architecture
# supports are rebuilt; the others are recognised (and then refused with a clear message).
UPSTREAM_SUPPORTED = ("DetectionModel", "Model", "Detect", "Conv", "Bottleneck", "C3", "SPPF", "Concat")
_UPSTREAM_OTHER = (
    "Focus", "SPP", "BottleneckCSP", "C3TR", "C3SPP", "C3Ghost", "C3x", "GhostConv", "GhostBottleneck",
    "DWConv", "DWConvTranspose2d", "CrossConv", "Contract", "Expand", "Segment", "Proto", "Classify",
    "SegmentationModel", "ClassificationModel", "TransformerLayer", "TransformerBlock", "MixConv2d",
    "Ensemble", "AutoShape", "DetectMultiBackend", "BaseModel",
)
UPSTREAM_MODULES = ("models.yolo", "models.common", "models.experimental")
_TORCH_NN = {
    "torch.nn.modules.conv": ("Conv2d", "ConvTranspose2d"),
    "torch.nn.modules.batchnorm": ("BatchNorm2d",),
    "torch.nn.modules.activation": ("SiLU", "ReLU", "LeakyReLU", "Hardswish", "ReLU6", "Sigmoid", "Tanh"),
    "torch.nn.modules.linear": ("Identity", "Linear"),
    "torch.nn.modules.container": ("Sequential", "ModuleList", "ModuleDict"),
    "torch.nn.modules.pooling": ("MaxPool2d", "AdaptiveAvgPool2d"),
    "torch.nn.modules.upsampling": ("Upsample",),
    "torch.nn.modules.dropout": ("Dropout",),
    "torch.nn.modules.flatten": ("Flatten",),
}
_STORAGE_DTYPES = {
    "HalfStorage": torch.float16, "FloatStorage": torch.float32, "DoubleStorage": torch.float64,
    "BFloat16Storage": torch.bfloat16, "LongStorage": torch.int64, "IntStorage": torch.int32,
    "ShortStorage": torch.int16, "CharStorage": torch.int8, "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool, "UntypedStorage": torch.uint8,
}
_DTYPES = ("float16", "float32", "float64", "bfloat16", "int64", "int32", "int16", "int8", "uint8", "bool",
           "half", "float", "double", "long", "int")


def _inert_names() -> frozenset[str]:
    names = set()
    for mod in UPSTREAM_MODULES:
        for prefix in ("", "yolov5."):
            names.update(f"{prefix}{mod}.{n}" for n in UPSTREAM_SUPPORTED + _UPSTREAM_OTHER)
    for mod, classes in _TORCH_NN.items():
        names.update(f"{mod}.{n}" for n in classes)
    names.add("argparse.Namespace")
    return frozenset(names)


INERT_CLASSES = _inert_names()


class Inert:
    """A stand-in for an allowlisted class: it records its name, constructor args and state, nothing else."""

    qualname = "?"

    def __init__(self, *args, **kwargs):
        self.args = args
        self.kwargs = kwargs
        self.state: Any = {}

    def __setstate__(self, state):
        self.state = state if state is not None else {}

    def __reduce__(self):  # pragma: no cover - never re-pickled
        raise TypeError("inert stand-in")

    @property
    def short(self) -> str:
        return self.qualname.rsplit(".", 1)[-1]

    def get(self, key, default=None):
        st = self.state
        if isinstance(st, tuple) and len(st) == 2 and isinstance(st[0], dict):  # (__dict__, slots)
            st = st[0]
        return st.get(key, default) if isinstance(st, dict) else default

    def __repr__(self):
        return f"<inert {self.qualname}>"


@dataclasses.dataclass(frozen=True)
class _StorageType:
    dtype: torch.dtype


class _Refused(Exception):
    def __init__(self, name: str):
        super().__init__(name)
        self.name = name


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    if not isinstance(storage, torch.Tensor):
        raise pickle.UnpicklingError("tensor without storage")
    return storage.as_strided(tuple(size), tuple(stride), int(storage_offset))


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _rebuild_tensor_v2(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    if func not in (_rebuild_tensor_v2, _rebuild_tensor, _rebuild_parameter):
        raise pickle.UnpicklingError("unexpected tensor rebuild function")
    return func(*args)


def _reconstructor(cls, base, state):
    """copyreg._reconstructor, for protocol 0/1 pickles: only ever makes inert stand-ins."""
    if not (isinstance(cls, type) and issubclass(cls, Inert)):
        raise pickle.UnpicklingError("copyreg._reconstructor for a non-model class")
    return cls()


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    """What protocol-2 pickles use for bytes (``_codecs.encode(text, 'latin1')``); latin-1/utf-8 only."""
    if not isinstance(obj, str) or encoding not in ("latin1", "latin-1", "utf-8", "utf8"):
        raise pickle.UnpicklingError(f"_codecs.encode with {type(obj).__name__}/{encoding!r}")
    return obj.encode(encoding, errors if errors in ("strict",) else "strict")


def _path_str(*parts):
    return "/".join(str(p) for p in parts)


_FUNCTIONS = {
    "torch._utils._rebuild_tensor_v2": _rebuild_tensor_v2,
    "torch._utils._rebuild_tensor": _rebuild_tensor,
    "torch._utils._rebuild_parameter": _rebuild_parameter,
    "torch._utils._rebuild_parameter_with_state": _rebuild_parameter,
    "torch._tensor._rebuild_from_type_v2": _rebuild_from_type_v2,
    "collections.OrderedDict": collections.OrderedDict,
    "_codecs.encode": _codecs_encode,
    "builtins.set": set,
    "builtins.frozenset": frozenset,
    "builtins.slice": slice,
    "builtins.complex": complex,
    "copyreg._reconstructor": _reconstructor,
    "torch.Size": tuple,
    "torch.device": str,
    "pathlib.PosixPath": _path_str,
    "pathlib.WindowsPath": _path_str,
    "pathlib.PurePosixPath": _path_str,
    "pathlib.PureWindowsPath": _path_str,
}


def _numpy_allowed() -> dict[str, Any]:
    from numpy._core import multiarray  # numpy >= 2

    out = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[f"{mod}._reconstruct"] = multiarray._reconstruct
        out[f"{mod}.scalar"] = multiarray.scalar
    out["numpy.ndarray"] = np.ndarray
    out["numpy.dtype"] = np.dtype
    for name in ("float64", "float32", "float16", "int64", "int32", "uint8", "bool_"):
        out[f"numpy.{name}"] = getattr(np, name)
    return out


_FUNCTIONS.update(_numpy_allowed())
for _n, _dt in _STORAGE_DTYPES.items():
    _FUNCTIONS[f"torch.{_n}"] = _StorageType(_dt)
    _FUNCTIONS[f"torch.cuda.{_n}"] = _StorageType(_dt)
for _n in _DTYPES:
    _FUNCTIONS[f"torch.{_n}"] = getattr(torch, _n)
del _n, _dt
_FUNCTIONS = types.MappingProxyType(_FUNCTIONS)  # read-only from here on
ALLOWED_GLOBALS = frozenset(_FUNCTIONS) | INERT_CLASSES

def _py3_name(module: str, name: str) -> tuple[str, str]:
    """Undo the Python 2 names that protocol-2 pickles carry (as pickle's own Unpickler does)."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickles only :data:`ALLOWED_GLOBALS`; tensors come from ``records`` (zip entry reader)."""

    def __init__(self, file, read_record, byteorder: str = "little"):
        super().__init__(file)
        self._read_record = read_record
        self._byteorder = byteorder
        self._storages: dict[str, torch.Tensor] = {}
        self._standins: dict[str, type] = {}

    def find_class(self, module, name):
        module, name = _py3_name(module, name)
        full = f"{module}.{name}"
        if full in INERT_CLASSES:
            cls = self._standins.get(full)
            if cls is None:
                cls = type(name, (Inert,), {"qualname": full})
                self._standins[full] = cls
            return cls
        if full in _FUNCTIONS:
            return _FUNCTIONS[full]
        raise _Refused(full)

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] in ("storage", b"storage")):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r:.60}")
        _, stype, key, _location, numel = pid[:5]
        if not isinstance(stype, _StorageType):
            raise pickle.UnpicklingError("storage of an unknown type")
        key = str(key)
        cached = self._storages.get(key)
        if cached is not None:
            return cached
        raw = self._read_record(f"data/{key}")
        itemsize = torch.empty(0, dtype=stype.dtype).element_size()
        if len(raw) < int(numel) * itemsize:
            raise pickle.UnpicklingError(f"storage record {key} is truncated")
        raw = raw[: int(numel) * itemsize]
        if self._byteorder == "big" and itemsize > 1:
            np_dt = torch.empty(0, dtype=stype.dtype).numpy().dtype if stype.dtype != torch.bfloat16 else None
            if np_dt is None:
                raise pickle.UnpicklingError("big-endian bfloat16 storage")
            arr = np.frombuffer(raw, dtype=np_dt.newbyteorder(">")).astype(np_dt)
            t = torch.from_numpy(arr.copy())
        elif int(numel) == 0:
            t = torch.empty(0, dtype=stype.dtype)
        else:
            t = torch.frombuffer(bytearray(raw), dtype=stype.dtype)
        self._storages[key] = t
        return t


# ---------------------------------------------------------------------------------- reading files

def _exists(path: pathlib.Path) -> None:
    if not path.exists():
        raise UserError(f"checkpoint {path} does not exist; give the path of a .pt file")
    if path.is_dir():
        raise UserError(f"checkpoint {path} is a directory; give the path of a .pt file")


def read_payload(path) -> Any:
    """The top-level object of a torch zip checkpoint, unpickled through the allowlist.

    Upstream's classes come back as :class:`Inert` stand-ins; tensors as CPU tensors (their
    saved dtype). Raises UserError for a missing, non-torch, corrupt or disallowed file.
    """
    path = pathlib.Path(path)
    _exists(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        raise UserError(f"checkpoint {path}: cannot read it ({exc.strerror})") from None
    if not zipfile.is_zipfile(path):
        if head[:1] == b"\x80" or head[:2] == b"\x80\x02":
            raise UserError(f"checkpoint {path}: legacy (torch < 1.6) format is not supported; re-save it with torch.save in a recent torch")
        raise UserError(f"checkpoint {path}: not a torch checkpoint (not a zip archive); give a .pt file written by torch.save")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise UserError(f"checkpoint {path}: corrupt zip archive ({exc}); re-copy or re-save the file") from None
    with zf:
        names = zf.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1] or [n for n in names if n == "data.pkl"]
        if not pkl:
            what = "a TorchScript archive" if any(n.endswith("constants.pkl") for n in names) else "a zip file without data.pkl"
            raise UserError(f"checkpoint {path}: {what}, not a torch.save checkpoint; give a .pt file written by torch.save")
        prefix = pkl[0][: -len("data.pkl")]
        try:
            byteorder = zf.read(prefix + "byteorder").decode().strip() if prefix + "byteorder" in names else "little"
        except (zipfile.BadZipFile, OSError, ValueError, UnicodeDecodeError):
            byteorder = "little"

        def read_record(name):
            try:
                return zf.read(prefix + name)
            except KeyError:
                raise pickle.UnpicklingError(f"missing record {name}") from None

        try:
            data = zf.read(pkl[0])
            return RestrictedUnpickler(io.BytesIO(data), read_record, byteorder).load()
        except _Refused as exc:
            raise UserError(
                f"checkpoint {path}: refused to load: its pickle names the global '{exc.name}', which is not on the "
                f"allowlist of model classes, tensors and plain data (nothing was run); load only files you trust, "
                f"or re-save the weights as a plain state_dict") from None
        except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, ValueError, TypeError, KeyError,
                AttributeError, IndexError, RuntimeError, OSError, UnicodeDecodeError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"checkpoint {path}: corrupt or truncated ({msg[:120]}); re-copy or re-save the file") from None
