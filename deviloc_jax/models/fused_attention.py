"""Fused softmax attention for XLA:CPU: a C++ kernel (AVX-512 or AVX2 + FMA) behind the XLA FFI.

XLA:CPU runs attention as a logits matmul, a softmax and a value matmul over the whole
[Nq, Nk] logits. The kernel (fused_attention.cc) works on 48-query tiles whose logits stay
in L2, with register-blocked FMAs, and shifts the softmax by the row maximum as torch does;
at PIN's sizes it is faster than XLA's attention on both instruction sets (docs/benchmarks.md).

One source is built per instruction set (`ISAS`, best first); the one that runs is the best
this CPU has (`chosen_isa`), or the one DEVILOC_FUSED_ATTENTION names ("avx512", "avx2"; "0"
turns the kernel off). It is compiled with the system C++ compiler ($CXX, else g++ or c++) on
first use into `$DEVILOC_CACHE/kernels/` (file name keyed by the ISA, source, flags, compiler and
jaxlib) and registered as the FFI targets `deviloc_attention_<isa>_d32` / `_d64`. Where that
cannot happen (not x86-64 Linux, neither ISA, no compiler, build failure, or disabled),
`unavailable_reason()` says why and PIN uses XLA's attention (same results, slower).

    if unavailable_reason() is None and supports(head_dim=64, num_keys=1000):
        out = attention(q, kv, bias, head_dim=64)   # q [Nq, H*64], kv [Nk, 2*H*64] -> [Nq, H*64]
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jaxlib

from deviloc_jax.paths import default_cache_dir

HEAD_DIMS = (32, 64)
_SOURCE = Path(__file__).with_suffix(".cc")
_FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC")
# instruction set -> (its compiler flags, the /proc/cpuinfo flags it needs), best first
ISAS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "avx512": (("-mavx512f", "-mavx512dq", "-mfma", "-DDEVILOC_AVX512"), ("avx512f", "avx512dq", "fma")),
    "avx2": (("-mavx2", "-mfma", "-DDEVILOC_AVX2"), ("avx2", "fma")),
}
_ENV = "DEVILOC_FUSED_ATTENTION"


def _target(isa: str, head_dim: int) -> str:
    return f"deviloc_attention_{isa}_d{head_dim}"


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


def _setting() -> str:
    """DEVILOC_FUSED_ATTENTION: "0", "1" (the default: the best ISA) or one of ISAS."""
    value = os.environ.get(_ENV, "1")
    if value not in ("0", "1", *ISAS):
        raise ValueError(f"{_ENV}={value!r}: expected 0 (off), 1 (the best instruction set this CPU has) "
                         f"or one of {', '.join(ISAS)}")
    return value


def cpu_isas() -> list[str]:
    """The ISAS this machine can run (x86-64 Linux and the CPU flags), best first."""
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return []
    flags = _cpu_flags()
    return [isa for isa, (_, needs) in ISAS.items() if set(needs) <= flags]


def chosen_isa() -> str | None:
    """The instruction set the kernel is built for: the one DEVILOC_FUSED_ATTENTION names, else the
    best this CPU has (None: disabled, or none)."""
    setting = _setting()
    if setting == "0":
        return None
    if setting in ISAS:
        return setting
    return next(iter(cpu_isas()), None)


def build(out_dir: Path, cxx: str, isa: str) -> Path:
    """Compiles the kernel for `isa` (a key of ISAS) into out_dir (atomically; reused when present).
    Returns the .so path. Raises RuntimeError with the compiler's message on failure."""
    flags = _FLAGS + ISAS[isa][0]
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(b"\0".join([source, " ".join(flags).encode(), cxx.encode(),
                                     jaxlib.__version__.encode()])).hexdigest()[:16]
    lib = out_dir / f"fused_attention-{isa}-{key}.so"
    if lib.exists():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    cmd = [cxx, *flags, f"-I{jax.ffi.include_dir()}", str(_SOURCE), "-o", tmp]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"`{' '.join(cmd)}` failed:\n{res.stderr[-2000:]}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


@functools.cache
def unavailable_reason() -> str | None:
    """None once the kernel of `chosen_isa()` is built, loaded and registered; else why it cannot be
    used (with a warning where it should have worked: no compiler, build or load failure).
    Cached: after changing DEVILOC_FUSED_ATTENTION call `unavailable_reason.cache_clear()`."""
    isa = chosen_isa()
    if _setting() == "0":
        return f"disabled by {_ENV}=0"
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return f"needs x86-64 Linux, this is {platform.system()} {platform.machine()}"
    if isa is None:
        return "this CPU has none of " + "; ".join(f"{i} ({', '.join(n)})" for i, (_, n) in ISAS.items())
    missing = [f for f in ISAS[isa][1] if f not in _cpu_flags()]
    if missing:
        return f"this CPU lacks {', '.join(missing)} ({isa})"
    cxx = _compiler()
    try:
        if cxx is None:
            raise RuntimeError("no C++ compiler found (set CXX, or install g++)")
        lib = ctypes.cdll.LoadLibrary(str(build(default_cache_dir() / "kernels", cxx, isa)))
    except (OSError, RuntimeError) as e:
        reason = f"could not build or load {_SOURCE.name} for {isa}: {e}"
        warnings.warn(f"fused CPU attention unavailable, PIN falls back to XLA's (slower): {reason}", stacklevel=2)
        return reason
    for d in HEAD_DIMS:
        jax.ffi.register_ffi_target(_target(isa, d), jax.ffi.pycapsule(getattr(lib, f"AttentionD{d}")),
                                    platform="cpu")
    return None


def runs_by_default() -> bool:
    """Whether jitted code lowers for the CPU by default and the kernel is available there."""
    return jax.default_backend() == "cpu" and unavailable_reason() is None


def supports(head_dim: int, num_keys: int) -> bool:
    """Whether the kernel handles this head width and key count (shapes are static)."""
    return head_dim in HEAD_DIMS and num_keys >= 1


def attention(q, kv, bias, head_dim: int):
    """Multi-head softmax attention on the CPU (needs `unavailable_reason() is None`).

    q: [Nq, H*D] float32 queries before the 1/sqrt(D) scaling (head h in columns h*D:(h+1)*D).
    kv: [Nk, 2*H*D] float32: keys in the first H*D columns, then values, same head order.
    bias: [Nk] float32 added to every logit (0 = valid key, -1e30 = masked).
    head_dim: D, one of HEAD_DIMS.
    Returns [Nq, H*D]: softmax(q_h k_h^T / sqrt(D) + bias) v_h per head. Not differentiable by
    itself (PIN wraps it in a custom VJP); under vmap it runs once per batch element.
    """
    return jax.ffi.ffi_call(_target(chosen_isa(), head_dim), jax.ShapeDtypeStruct(q.shape, q.dtype),
                            vmap_method="sequential")(q, kv, bias)
