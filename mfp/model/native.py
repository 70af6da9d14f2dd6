"""The fused CPU kernel of selective attention's score map (`selective_kernel.c`), compiled on
first use and called through ctypes.

`score_map(...)` equals, to float rounding, the composed path of `SelectiveAttention` from the
scaled, masked scores to the heads' merged values (softmax, ReLU^2, the pair gate, the mix and
the value product) for the selective, weighted and sparse modes; the tests compare the two, and
the frozen reference outputs pin both. It runs only in eager CPU fp32 inference (`active`):
autograd, tracing, compiling, exporting and autocast keep the composed ops, whose graphs the
exporters and inductor understand.

Why C and ctypes: the kernel needs no PyTorch headers, so gcc builds it in about a second
(a torch C++ extension takes most of a minute), and one ctypes call costs a few microseconds
against the ~15 operator dispatches it replaces. It links the OpenMP runtime the process
already has (PyTorch's libgomp), so it runs on the same threads as PyTorch's own kernels.

Build: `$CC` (else `cc`) with `-O3 -march=native -fopenmp`, into `$MFP_KERNEL_CACHE` (else
`~/.cache/mfp/kernels`), named by a hash of the source, the compiler command and the CPU's
model and flags, so a home directory shared by different machines keeps one build per CPU.
The file is written atomically, so concurrent processes can build it at the same time. Where
the build fails (no compiler), one warning is logged and the composed path runs.
`MFP_NATIVE=0` (or `set_native(False)`) turns the kernel off.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from torch import Tensor

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("selective_kernel.c")
FLAGS = ("-O3", "-march=native", "-fopenmp", "-fPIC", "-shared")
MODES = {"selective": 0, "weighted": 1, "sparse": 2}

_enabled = os.environ.get("MFP_NATIVE", "1") != "0"
_library: ctypes.CDLL | None = None
_failure: str | None = None  # why the kernel is unavailable, once known


def set_native(enabled: bool) -> bool:
    """Turn the kernel on or off for this process (tests and benchmarks compare both); returns
    the previous setting."""
    global _enabled
    previous, _enabled = _enabled, bool(enabled)
    return previous


def _cpu_identity() -> str:
    """The CPU's model name and flags (what `-march=native` compiles for)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    keep = [ln for ln in lines if ln.startswith(("model name", "flags"))][:2]
    return "\n".join(keep) or platform.machine()


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


def library_path(compiler: str) -> Path:
    """Where the build for this source, compiler and CPU lives."""
    key = hashlib.sha256(b"\0".join([SOURCE.read_bytes(), compiler.encode(),
                                     " ".join(FLAGS).encode(),
                                     _cpu_identity().encode()])).hexdigest()[:16]
    root = Path(os.environ.get("MFP_KERNEL_CACHE", Path.home() / ".cache" / "mfp" / "kernels"))
    return root / f"selective_kernel-{key}.so"


def _build(compiler: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, suffix=".so.tmp")
    os.close(fd)
    try:
        result = subprocess.run([compiler, *FLAGS, str(SOURCE), "-o", tmp],
                                capture_output=True, text=True, timeout=120)
        if result.returncode != 0:
            raise RuntimeError(f"{compiler} failed: {result.stderr.strip()[-500:]}")
        os.replace(tmp, target)  # atomic: another process sees no file or the whole file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> ctypes.CDLL | None:
    """The compiled kernel (built on first use), or None with the reason in `_failure`."""
    global _library, _failure
    if _library is not None or _failure is not None:
        return _library
    try:
        compiler = _compiler()
        if compiler is None:
            raise RuntimeError("no C compiler on PATH (set CC, or apt-get install gcc)")
        path = library_path(compiler)
        if not path.exists():
            start = time.perf_counter()
            _build(compiler, path)
            log.info("built mfp's fused selective-attention kernel in %.1f s: %s",
                     time.perf_counter() - start, path)
        lib = ctypes.CDLL(str(path))
        fn = lib.mfp_selective_attention
        i64, ptr, f32 = ctypes.c_int64, ctypes.c_void_p, ctypes.c_float
        fn.argtypes = [i64] * 6 + [ptr] + [i64] * 4 + [ptr] + [i64] * 5 + [ptr] + [i64] * 3 + [
            ctypes.c_int, f32, ptr, ptr, ptr, ptr, ctypes.c_int]
        fn.restype = ctypes.c_int
        _library = lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        _failure = f"{type(err).__name__}: {err}"
        log.warning("mfp's fused selective-attention kernel is unavailable (%s); the composed "
                    "tensor operators run instead (same results, slower inference)", _failure)
    return _library


def unavailable() -> str | None:
    """Why the kernel cannot run here (None: it can), building it if needed."""
    _load()
    return _failure


def active(x: Tensor) -> bool:
    """Whether `score_map` runs for the input `x`: eager CPU fp32 inference with the kernel
    built. Cheap tests first; the build happens on the first call that passes them."""
    return (_enabled and not torch.is_grad_enabled() and x.device.type == "cpu"
            and x.dtype == torch.float32 and not torch.jit.is_tracing()
            and not torch.jit.is_scripting() and not torch.compiler.is_compiling()
            and not torch.compiler.is_exporting() and not torch.is_autocast_enabled("cpu")
            and _load() is not None)


def score_map(query: Tensor, q_col: int, u_col: int, context: Tensor, k_col: int, v_col: int,
              g_col: int, bias: Tensor, *, heads: int, head_dim: int, gate_hidden: int,
              mode: str, scale: float, gate_weight: Tensor | None, gate_bias: Tensor | None,
              mix: Tensor | None) -> Tensor:
    """The heads' attention values, merged: [B, L_q, heads * head_dim].

    query [B, L_q, C_q] holds q at column q_col (and the gate's query half at u_col);
    context [B, L_k, C_k] holds k, v and the gate's key half at k_col, v_col, g_col (the same
    tensor for self-attention); both with unit stride along C. bias [B, 1, L_q or 1, L_k]: 0
    where a key is allowed, -inf where not. gate_weight [1, H] and gate_bias [1] (selective) or
    mix, the dense weight w_1 (weighted), as tensors (read in place, no host copy).
    """
    fn = _library.mfp_selective_attention
    b, l_q = query.shape[0], query.shape[1]
    l_k = context.shape[1]
    if query.stride(2) != 1 or context.stride(2) != 1 or bias.dtype != torch.float32:
        raise ValueError("score_map needs fp32 inputs with unit stride along the channels")
    out = query.new_empty(b, l_q, heads * head_dim)
    gate_w = 0 if gate_weight is None else gate_weight.data_ptr()
    gate_b = 0 if gate_bias is None else gate_bias.data_ptr()
    mix_p = 0 if mix is None else mix.data_ptr()
    m_row = bias.stride(2) if bias.shape[2] > 1 else 0
    failed = fn(b, l_q, l_k, heads, head_dim, gate_hidden,
                query.data_ptr(), query.stride(0), query.stride(1), q_col, u_col,
                context.data_ptr(), context.stride(0), context.stride(1), k_col, v_col, g_col,
                bias.data_ptr(), bias.stride(0), m_row, bias.stride(3),
                MODES[mode], scale, gate_w, gate_b, mix_p, out.data_ptr(),
                torch.get_num_threads())
    if failed:
        raise MemoryError("the selective-attention kernel could not allocate its scratch")
    return out
