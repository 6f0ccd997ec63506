"""The instruction sets of the host CPU that decide how INT8 graphs run, and which INT8 forms are
exact on it.

onnxruntime's CPU provider (MLAS) runs a QDQ-quantized convolution as an integer GEMM whose
kernel depends on the CPU:

* x86-64 with AVX512-VNNI, AVX-VNNI or AMX: ``VPDPBUSD`` (or the AMX tile unit) multiplies uint8
  activations by int8 weights and accumulates in int32: every form is exact, U8S8 the fastest.
* x86-64 with AVX2 or AVX-512 but no VNNI: U8S8 runs on ``VPMADDUBSW``, which adds two u8 x s8
  products into a *saturating int16* (255 x 127 x 2 = 64,770 > 32,767): a U8S8 graph can compute
  something other than what it says. Two forms avoid it: weights limited to 7 bits
  (``reduce_range``: |w| <= 64, so 255 x 64 x 2 = 32,640 fits) and U8U8 (the kernel widens to int16
  before multiplying). onnxruntime's quantization documentation describes this.
* ARM64: the NEON and dot-product (``SDOT``/``UDOT``) kernels accumulate in int32; no form
  saturates.

:func:`host_isa` reads the host's features (``/proc/cpuinfo`` on Linux, else llvmlite's view of
the host CPU, which numba brings) into the canonical names of :data:`ISA_NAMES`; the bundle labels
its graphs with these names (``edge.bundle``) and the detector picks a graph that is exact on the
host (``edge.detector``). Everything here is a pure function of a feature set, so tests pass any
set they like.
"""

from __future__ import annotations

import functools
import os
import platform
from collections.abc import Iterable

#: canonical instruction-set names (what bundle.json may name)
ISA_NAMES = (
    "x86_64",        # any 64-bit x86 CPU
    "avx2",
    "avx512",        # AVX-512 F + BW (the integer kernels need BW)
    "avx512_vnni",
    "avx_vnni",      # VEX-encoded VNNI (Alder Lake and later, Zen 5)
    "avx512_bf16",
    "amx_int8",
    "amx_bf16",
    "arm64",         # any 64-bit ARM CPU (NEON is part of the base ISA)
    "arm_dotprod",   # SDOT/UDOT (ARMv8.2 dot product)
    "arm_i8mm",      # SMMLA/UMMLA (ARMv8.6 int8 matrix multiply)
)

#: the INT8 forms of a cpu graph (edge-export writes them; docs/export.md)
INT8_FORMS = ("u8s8", "u8s8_rr", "u8u8", "s8s8")

# kernel classes of onnxruntime's integer GEMM
INT32_ACCUMULATE = "int32"  # every form exact
INT16_PAIRS = "int16-pairs"  # VPMADDUBSW: U8S8 with full-range weights can saturate
NO_INT8 = "none"  # no SIMD integer kernel known (the INT8 forms fall back to slow generic code)

_X86_FLAGS = {  # /proc/cpuinfo flag -> canonical name
    "avx2": "avx2",
    "avx512_vnni": "avx512_vnni",
    "avx_vnni": "avx_vnni",
    "avx512_bf16": "avx512_bf16",
    "amx_int8": "amx_int8",
    "amx_bf16": "amx_bf16",
}
_ARM_FLAGS = {"asimddp": "arm_dotprod", "i8mm": "arm_i8mm"}
_LLVM_FEATURES = {  # llvmlite host feature -> canonical name
    "avx2": "avx2",
    "avx512vnni": "avx512_vnni",
    "avxvnni": "avx_vnni",
    "avx512bf16": "avx512_bf16",
    "amx-int8": "amx_int8",
    "amx-bf16": "amx_bf16",
    "dotprod": "arm_dotprod",
    "i8mm": "arm_i8mm",
}


def parse_cpuinfo(text: str, machine: str) -> frozenset[str]:
    """Canonical ISA names from the text of ``/proc/cpuinfo`` (x86 ``flags`` / ARM ``Features``)."""
    out: set[str] = set()
    flags: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            flags |= set(value.split())
            break  # the first CPU stands for all (a hybrid CPU exposes the common set)
    m = machine.lower()
    if m in ("x86_64", "amd64"):
        out.add("x86_64")
        out |= {name for flag, name in _X86_FLAGS.items() if flag in flags}
        if {"avx512f", "avx512bw"} <= flags:
            out.add("avx512")
    elif m in ("aarch64", "arm64"):
        out.add("arm64")
        out |= {name for flag, name in _ARM_FLAGS.items() if flag in flags}
    return frozenset(out)


def from_llvm_features(features: Iterable[str], machine: str) -> frozenset[str]:
    """Canonical ISA names from llvmlite's host feature names (those that are enabled)."""
    feats = set(features)
    out: set[str] = set()
    m = machine.lower()
    if m in ("x86_64", "amd64"):
        out.add("x86_64")
        if {"avx512f", "avx512bw"} <= feats:
            out.add("avx512")
    elif m in ("aarch64", "arm64"):
        out.add("arm64")
    out |= {name for feat, name in _LLVM_FEATURES.items() if feat in feats}
    return frozenset(n for n in out if _family(n) in (None, "x86" if "x86_64" in out else "arm"))


def _family(name: str) -> str | None:
    if name.startswith(("avx", "amx")) or name == "x86_64":
        return "x86"
    if name.startswith("arm"):
        return "arm"
    return None


@functools.lru_cache(maxsize=1)
def host_isa() -> frozenset[str]:
    """The host's canonical ISA names (cached). ``EARLAP_ISA`` (comma separated) overrides it, for
    trying what the detector would do on another CPU."""
    forced = os.environ.get("EARLAP_ISA")
    if forced:
        return check_names((s.strip() for s in forced.split(",") if s.strip()), "EARLAP_ISA")
    machine = platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            found = parse_cpuinfo(f.read(), machine)
        if found:
            return found
    except OSError:
        pass
    try:
        import llvmlite.binding as llvm

        feats = llvm.get_host_cpu_features()
        return from_llvm_features([k for k, on in feats.items() if on], machine)
    except Exception:  # no llvmlite, or a platform it cannot read: only the architecture is known
        m = machine.lower()
        return frozenset({"x86_64"} if m in ("x86_64", "amd64") else {"arm64"} if m in ("aarch64", "arm64") else set())


def check_names(names: Iterable[str], where: str) -> frozenset[str]:
    """``names`` as a frozenset, or ValueError naming the first unknown one and ``where``."""
    out = frozenset(names)
    bad = sorted(out - set(ISA_NAMES))
    if bad:
        raise ValueError(f"{where}: unknown instruction set {bad[0]!r} (known: {', '.join(ISA_NAMES)})")
    return out


def int8_kernel(isa: Iterable[str]) -> str:
    """The integer-GEMM class onnxruntime uses on a CPU with ``isa`` (see the module doc)."""
    s = set(isa)
    if s & {"avx512_vnni", "avx_vnni", "amx_int8"}:
        return INT32_ACCUMULATE
    if "arm64" in s:
        return INT32_ACCUMULATE
    if s & {"avx2", "avx512"}:
        return INT16_PAIRS
    return NO_INT8


def exact_forms(isa: Iterable[str]) -> tuple[str, ...]:
    """The INT8 forms that compute exactly what their graph says on a CPU with ``isa``."""
    k = int8_kernel(isa)
    if k == INT32_ACCUMULATE:
        return INT8_FORMS
    if k == INT16_PAIRS:
        return tuple(f for f in INT8_FORMS if f != "u8s8" and f != "s8s8")
    return ()


def form_isa(form: str) -> list[str]:
    """The label a cpu graph of ``form`` carries in bundle.json: the instruction sets it is right
    for (exact there, and the form onnxruntime runs fast there)."""
    if form == "u8s8":  # fastest where int32 accumulation is native; may saturate elsewhere
        return ["avx512_vnni", "avx_vnni", "amx_int8", "arm64"]
    if form in ("u8s8_rr", "u8u8"):  # exact on every kernel class; the form for x86 without VNNI
        return ["avx2", "avx512", "avx512_vnni", "avx_vnni", "amx_int8", "arm64"]
    if form == "s8s8":
        return ["avx512_vnni", "avx_vnni", "amx_int8", "arm64"]
    raise ValueError(f"unknown INT8 form {form!r} (known: {', '.join(INT8_FORMS)})")


def describe(isa: Iterable[str]) -> str:
    """A short human line: ``x86_64 avx2 avx512 (no VNNI: U8S8 may saturate)``."""
    s = sorted(set(isa), key=lambda n: ISA_NAMES.index(n) if n in ISA_NAMES else 99)
    k = int8_kernel(s)
    note = {INT32_ACCUMULATE: "int32 accumulation: every INT8 form exact",
            INT16_PAIRS: "no VNNI: U8S8 may saturate, U8U8 / 7-bit weights are exact",
            NO_INT8: "no known INT8 kernel"}[k]
    return f"{' '.join(s) or 'unknown'} ({note})"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip().lower() in ("model name", "hardware", "cpu model") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def host_info() -> dict:
    """What run summaries record about the host: CPU model, cores, ISA names, INT8 kernel class."""
    isa = host_isa()
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "isa": sorted(isa), "int8_kernel": int8_kernel(isa),
            "exact_int8_forms": list(exact_forms(isa))}
