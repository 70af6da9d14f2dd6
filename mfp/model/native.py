"""mfp's fused CPU kernels, compiled on first use and called through ctypes, one library:
- eager CPU inference of the whole network in one call (`branch_kernel.c`): `trunk`
  (MFPNet.forward: the per-agent encoder, the social stack, the mode queries, the head, the
  shared offset and the constant-velocity anchor). Its parts are calls of their own for the
  modules run alone: `encode_agents` (MFPNet.encode_agents: fill, embedding, MoE filter, both
  temporal branches, trend windows, fusion), `social_stack` (SocialEncoder), `mode_stack`
  (ModeQueryDecoder) and `temporal_branch` (one TemporalBranch). Each is the same function as
  the modules' composed operators (tests/model/test_branch_kernel.py and test_trunk_kernel.py
  compare them for every attention mode, mask and network option) and runs where
  `trunk_eligible` / `stack_eligible` / `encoder_eligible` hold: eager CPU fp32, no autograd,
  eval mode, widths in whole 16-lane vectors; everywhere else the modules' own ops run. The
  weights are read where the modules hold them on every call: the network call keeps its
  structures (a `_TrunkPlan`) while no parameter or buffer has moved, and the kernel rehashes
  the contents of what it packs, so weight averaging, checkpoint loads and replaced parameters
  are always seen;
- selective attention's score map (`selective_kernel.c`, this module's `score_map`), which the
  composed path calls in training too, and the hashed-mask dropout (`dropout_kernel.c`, called
  by `mfp.model.dropout`).

`score_map(...)` equals, to float rounding, the composed path of `SelectiveAttention` from the
scaled, masked scores to the heads' merged values (softmax, ReLU^2, the pair gate, the mix and
the value product) for the selective, weighted and sparse modes; the tests compare the two, and
the frozen reference outputs pin both. It runs in eager CPU fp32 inference and training
(`eligible`); tracing, compiling, exporting and autocast keep the composed ops, whose
graphs the exporters and inductor understand.

Training: where autograd records, `score_map` is one autograd node (`_ScoreMap`) whose forward
also applies dropout to the attention weights and whose backward is the kernel's too. It saves
the inputs (the packed projections, which their Linear produced anyway) and two floats per
query row and head (the softmax's maximum and normaliser), and recomputes the score-sized
intermediates in backward; the composed path keeps the scores, the softmax, the mixed weights,
the dropout mask, the gate and the head-split copies of q, k and v. The dropout mask is a hash
of a seed drawn from torch's generator and of each weight's index: the same distribution as
`F.dropout` (keep with 1 - p, kept weights scaled by 1 / (1 - p); p resolved to 2^-24), another
random stream, replayed exactly in backward and in a checkpoint's recompute (which restores the
generator).

Why C and ctypes: the kernel needs no PyTorch headers, so gcc builds it in about a second
(a torch C++ extension takes most of a minute), and one ctypes call costs a few microseconds
against the ~15 operator dispatches it replaces (~30 with their backward). It links the OpenMP runtime the process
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
import threading
import time
import weakref
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

log = logging.getLogger(__name__)

SOURCES = tuple(Path(__file__).with_name(name) for name in ("selective_kernel.c",
                                                             "dropout_kernel.c",
                                                             "branch_kernel.c"))
HEADERS = (Path(__file__).with_name("kernel_vectors.h"),)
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
    """Where the build for these sources, compiler and CPU lives."""
    key = hashlib.sha256(b"\0".join([*(f.read_bytes() for f in SOURCES + HEADERS),
                                     compiler.encode(),
                                     " ".join(FLAGS).encode(),
                                     _cpu_identity().encode()])).hexdigest()[:16]
    root = Path(os.environ.get("MFP_KERNEL_CACHE", Path.home() / ".cache" / "mfp" / "kernels"))
    return root / f"mfp_kernels-{key}.so"


def _build(compiler: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, suffix=".so.tmp")
    os.close(fd)
    try:
        result = subprocess.run([compiler, *FLAGS, *map(str, SOURCES), "-o", tmp],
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
            log.info("built mfp's fused CPU kernels in %.1f s: %s",
                     time.perf_counter() - start, path)
        lib = ctypes.CDLL(str(path))
        ptr, cint, i64 = ctypes.c_void_p, ctypes.c_int, ctypes.c_int64
        problem = ctypes.POINTER(_Problem)
        lib.mfp_selective_attention_forward.argtypes = [problem, ptr, ptr, cint]
        lib.mfp_selective_attention_backward.argtypes = [problem, ptr, ptr, ptr, i64, i64, ptr,
                                                         i64, i64, ptr, cint]
        f32, u64 = ctypes.c_float, ctypes.c_uint64
        lib.mfp_dropout.argtypes = [ptr, ptr, ptr, i64, f32, u64, cint]
        lib.mfp_gelu_dropout.argtypes = [ptr, ptr, i64, f32, u64, cint]
        lib.mfp_gelu_dropout_backward.argtypes = [ptr, ptr, ptr, i64, f32, u64, cint]
        lib.mfp_temporal_branch_forward.argtypes = [ctypes.POINTER(_Branch), ptr, cint, ptr, i64]
        lib.mfp_encode_agents.argtypes = [ctypes.POINTER(_Encoder), ptr, cint, ptr, i64]
        lib.mfp_stack_cache_floats.argtypes = [ctypes.POINTER(_Branch)]
        lib.mfp_encoder_cache_floats.argtypes = [ctypes.POINTER(_Encoder)]
        lib.mfp_stack_cache_floats.restype = i64
        lib.mfp_trunk_forward.argtypes = [ctypes.POINTER(_Trunk), ctypes.POINTER(_TrunkBatch),
                                          ptr, ptr, ptr, cint, ptr, i64]
        lib.mfp_trunk_cache_floats.argtypes = [ctypes.POINTER(_Trunk),
                                               ctypes.POINTER(_TrunkBatch)]
        lib.mfp_trunk_cache_floats.restype = i64
        lib.mfp_trunk_forward.restype = cint
        lib.mfp_encoder_cache_floats.restype = i64
        for fn in (lib.mfp_selective_attention_forward, lib.mfp_selective_attention_backward,
                   lib.mfp_dropout, lib.mfp_gelu_dropout, lib.mfp_gelu_dropout_backward,
                   lib.mfp_temporal_branch_forward, lib.mfp_encode_agents):
            fn.restype = cint
        _library = lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        _failure = f"{type(err).__name__}: {err}"
        log.warning("mfp's fused CPU kernels are unavailable (%s); the composed tensor "
                    "operators run instead (same results, slower)", _failure)
    return _library


def unavailable() -> str | None:
    """Why the kernel cannot run here (None: it can), building it if needed."""
    _load()
    return _failure


def _in_graph() -> bool:
    """Whether torch.compile or torch.export is tracing."""
    return torch.compiler.is_compiling() or torch.compiler.is_exporting()


def _kernel_input(x: Tensor) -> bool:
    """Whether any kernel can take `x`: kernels on, CPU fp32, outside autocast and JIT
    tracing."""
    return (_enabled and x.device.type == "cpu" and x.dtype == torch.float32
            and not torch.jit.is_tracing() and not torch.jit.is_scripting()
            and not torch.is_autocast_enabled("cpu"))


def eligible(x: Tensor) -> bool:
    """Whether the kernels (`score_map`, and the dropouts of `mfp.model.dropout`) can run for
    the input `x`: eager CPU fp32 (inference or training) with the library built. Cheap tests
    first; the build happens on the first call that passes them."""
    return _kernel_input(x) and not _in_graph() and _load() is not None


class _Problem(ctypes.Structure):
    """The kernel's `Problem` (selective_kernel.c), field for field; the last five are derived
    there."""

    _fields_ = [(name, ctypes.c_int64) for name in
                ("batch", "len_q", "len_k", "heads", "head_dim", "gate_hidden")] + [
        ("query", ctypes.c_void_p)] + [(name, ctypes.c_int64) for name in
                                       ("q_batch", "q_row", "q_col", "u_col")] + [
        ("context", ctypes.c_void_p)] + [(name, ctypes.c_int64) for name in
                                         ("c_batch", "c_row", "k_col", "v_col", "g_col")] + [
        ("bias", ctypes.c_void_p)] + [(name, ctypes.c_int64) for name in
                                      ("m_batch", "m_row", "m_key")] + [
        ("mode", ctypes.c_int32), ("scale", ctypes.c_float), ("gate_w", ctypes.c_void_p),
        ("gate_b", ctypes.c_void_p), ("mix", ctypes.c_void_p), ("dropout", ctypes.c_float),
        ("seed", ctypes.c_uint64)] + [(name, ctypes.c_int64) for name in
                                      ("kp", "chunks", "dp", "dchunks", "width")]


def _pointer(t: Tensor | None) -> int:
    return 0 if t is None else t.data_ptr()


def _addresses(tensors) -> list[int]:
    """`_pointer` of each (inlined: the graph call takes ~240 per call)."""
    return [0 if t is None else t.data_ptr() for t in tensors]


class _Spec(NamedTuple):
    """What a call passes besides its tensors: the column layout, the heads, the mode."""

    q_col: int
    u_col: int
    k_col: int
    v_col: int
    g_col: int
    heads: int
    head_dim: int
    gate_hidden: int
    mode: str
    scale: float
    dropout: float


def _problem(query: Tensor, context: Tensor, bias: Tensor, gate_weight: Tensor | None,
             gate_bias: Tensor | None, mix: Tensor | None, spec: _Spec, seed: int) -> _Problem:
    """The kernel's problem for these tensors and `spec`."""
    (q_col, u_col, k_col, v_col, g_col, heads, head_dim, gate_hidden, mode, scale,
     dropout) = spec
    if query.stride(2) != 1 or context.stride(2) != 1 or bias.dtype != torch.float32:
        raise ValueError("score_map needs fp32 inputs with unit stride along the channels")
    return _Problem(
        query.shape[0], query.shape[1], context.shape[1], heads, head_dim, gate_hidden,
        query.data_ptr(), query.stride(0), query.stride(1), q_col, u_col,
        context.data_ptr(), context.stride(0), context.stride(1), k_col, v_col, g_col,
        bias.data_ptr(), bias.stride(0), bias.stride(2) if bias.shape[2] > 1 else 0,
        bias.stride(3), MODES[mode], scale, _pointer(gate_weight), _pointer(gate_bias),
        _pointer(mix), dropout, seed)


def dropout_seed(dropout: float) -> int:
    """A hashed dropout mask's seed, drawn from torch's generator, so seeding and checkpoint
    recomputes replay the mask (0 without dropout: nothing is drawn)."""
    return int(torch.randint(0, 2**62, (1,)).item()) if dropout > 0.0 else 0


def dropout_into(out: Tensor, x: Tensor, base: Tensor | None, p: float, seed: int) -> Tensor:
    """`out = base + x * factor` (`x * factor` without `base`), the factor 1 / (1 - p) where
    the hashed mask of `seed` keeps an element and 0 where it drops it (dropout_kernel.c);
    `out`, `x` and `base` contiguous fp32 tensors of one size (`out` may be `x`)."""
    _library.mfp_dropout(x.data_ptr(), _pointer(base), out.data_ptr(), x.numel(), p, seed,
                         torch.get_num_threads())
    return out


def gelu_dropout_into(out: Tensor, x: Tensor, p: float, seed: int) -> Tensor:
    """`out = GELU(x) * factor` (exact GELU, the factor as in `dropout_into`); `out` and `x`
    contiguous fp32 of one size."""
    _library.mfp_gelu_dropout(x.data_ptr(), out.data_ptr(), x.numel(), p, seed,
                              torch.get_num_threads())
    return out


def gelu_dropout_backward_into(grad_x: Tensor, x: Tensor, grad: Tensor, p: float,
                               seed: int) -> Tensor:
    """`grad_x = grad * factor * GELU'(x)`, the gradient of `gelu_dropout_into` with the same
    `p` and `seed`; all contiguous fp32 of one size."""
    _library.mfp_gelu_dropout_backward(x.data_ptr(), grad.data_ptr(), grad_x.data_ptr(),
                                       x.numel(), p, seed, torch.get_num_threads())
    return grad_x


def _forward(problem: _Problem, out: Tensor, stats: Tensor | None) -> Tensor:
    """Runs the kernel's forward into `out` (and the rows' softmax statistics into `stats`)."""
    if _library.mfp_selective_attention_forward(
            ctypes.byref(problem), out.data_ptr(), _pointer(stats), torch.get_num_threads()):
        raise MemoryError("the selective-attention kernel could not allocate its scratch")
    return out


class _ScoreMap(torch.autograd.Function):
    """The kernel's forward (with dropout) and backward as one autograd node. It saves the two
    packed projections, the mask, the gate's parameters and two floats per query row and head;
    the composed path saves the score-sized tensors (scores, softmax, mixed weights, the
    dropout mask, the gate) instead."""

    @staticmethod
    def forward(ctx, query, context, bias, gate_weight, gate_bias, mix, spec):
        b, l_q = query.shape[0], query.shape[1]
        seed = dropout_seed(spec.dropout)
        stats = query.new_empty(b, spec.heads, l_q, 2)
        out = _forward(_problem(query, context, bias, gate_weight, gate_bias, mix, spec, seed),
                       query.new_empty(b, l_q, spec.heads * spec.head_dim), stats)
        ctx.save_for_backward(query, context, bias, gate_weight, gate_bias, mix, stats)
        ctx.spec, ctx.seed, ctx.same = spec, seed, context is query
        return out

    @staticmethod
    def backward(ctx, grad_out):
        query, context, bias, gate_weight, gate_bias, mix, stats = ctx.saved_tensors
        gate_hidden, mode = ctx.spec.gate_hidden, ctx.spec.mode
        problem = _problem(query, context, bias, gate_weight, gate_bias, mix, ctx.spec, ctx.seed)
        grad_out = grad_out.contiguous()
        grad_query = torch.zeros_like(query, memory_format=torch.contiguous_format)
        # self-attention: one buffer (q, u and k, v, g are different columns of it)
        grad_context = grad_query if ctx.same else torch.zeros_like(
            context, memory_format=torch.contiguous_format)
        threads = torch.get_num_threads()
        partials = query.new_zeros(threads, gate_hidden + 2)
        if _library.mfp_selective_attention_backward(
                ctypes.byref(problem), stats.data_ptr(), grad_out.data_ptr(),
                grad_query.data_ptr(), grad_query.stride(0), grad_query.stride(1),
                grad_context.data_ptr(), grad_context.stride(0), grad_context.stride(1),
                partials.data_ptr(), threads):
            raise MemoryError("the selective-attention kernel could not allocate its scratch")
        params = partials.sum(0)
        grad_w = grad_b = grad_mix = None
        if mode == "selective":
            grad_w = params[:gate_hidden].view_as(gate_weight)
            grad_b = params[gate_hidden:gate_hidden + 1].view_as(gate_bias)
        if mode == "weighted":  # the kernel reads w_1 = mix[0]
            grad_mix = torch.zeros_like(mix)
            grad_mix[0] = params[gate_hidden + 1]
        return (grad_query, None if ctx.same else grad_context, None, grad_w, grad_b,
                grad_mix, None)


def score_map(query: Tensor, q_col: int, u_col: int, context: Tensor, k_col: int, v_col: int,
              g_col: int, bias: Tensor, *, heads: int, head_dim: int, gate_hidden: int,
              mode: str, scale: float, gate_weight: Tensor | None, gate_bias: Tensor | None,
              mix: Tensor | None, dropout: float = 0.0) -> Tensor:
    """The heads' attention values, merged: [B, L_q, heads * head_dim]; where autograd
    records, an autograd node whose backward is the kernel's (dropout p on the attention
    weights in training).

    query [B, L_q, C_q] holds q at column q_col (and the gate's query half at u_col);
    context [B, L_k, C_k] holds k, v and the gate's key half at k_col, v_col, g_col (the same
    tensor for self-attention); both with unit stride along C. bias [B, 1, L_q or 1, L_k]: 0
    where a key is allowed, -inf where not. gate_weight [1, H] and gate_bias [1] (selective) or
    mix, the dense weight w_1 (weighted), as tensors (read in place, no host copy).
    """
    spec = _Spec(q_col, u_col, k_col, v_col, g_col, heads, head_dim, gate_hidden, mode,
                 float(scale), float(dropout))
    if torch.is_grad_enabled():
        return _ScoreMap.apply(query, context, bias, gate_weight, gate_bias, mix, spec)
    problem = _problem(query, context, bias, gate_weight, gate_bias, mix, spec,
                       dropout_seed(dropout))
    return _forward(problem,
                    query.new_empty(query.shape[0], query.shape[1], heads * head_dim), None)


# --- the temporal branch in one call (branch_kernel.c) ----------------------------------------

BRANCH_MODES = {**MODES, "dense": 3}


class _BranchBlock(ctypes.Structure):
    """The kernel's `Block` (branch_kernel.c), field for field: one attention block's
    parameters, weights as PyTorch stores them ([out, in], contiguous)."""

    _fields_ = [(name, ctypes.c_void_p) for name in (
        "norm_q_w", "norm_q_b", *(f"proj_w{j}" for j in range(4)),
        *(f"proj_b{j}" for j in range(4)), "gate_w", "gate_b", "mix", "out_w", "out_b",
        "norm_ff_w", "norm_ff_b", "up_w", "up_b", "down_w", "down_b", "norm_kv_w", "norm_kv_b")]


class _Branch(ctypes.Structure):
    """The kernel's `Branch` (branch_kernel.c), field for field."""

    _fields_ = [(name, ctypes.c_int64) for name in (
        "count", "length", "dim", "heads", "head_dim", "gate_hidden", "ffn", "layers",
        "proj_width", "u_col", "q_col", "k_col", "v_col", "g_col")] + [
        ("mode", ctypes.c_int32), ("kind", ctypes.c_int32)] + [(name, ctypes.c_float) for name in (
            "scale", "eps_q", "eps_ff", "eps_out")] + [
        ("tokens", ctypes.c_void_p), ("t_batch", ctypes.c_int64), ("t_row", ctypes.c_int64),
        ("valid", ctypes.c_void_p), ("v_batch", ctypes.c_int64), ("v_row", ctypes.c_int64)] + [
        (name, ctypes.c_void_p) for name in ("pos", "summary", "norm_w", "norm_b")] + [
        ("blocks", ctypes.POINTER(_BranchBlock)), ("context", ctypes.c_void_p)] + [
        (name, ctypes.c_int64) for name in ("c_batch", "c_row", "context_len")]

_KINDS = {"branch": 0, "social": 1, "cross": 2}


def _fits_branch(block, cross: bool) -> bool:
    """Whether the kernel covers this AttentionBlock: self-attention (or cross-attention where
    `cross`), widths in whole 16-lane vectors, fp32 contiguous weights, the standard FFN
    (Linear -> GELU -> Dropout -> Linear)."""
    attn = block.attn
    up, act, _, down = block.ffn
    hidden = attn.gate_hidden if attn.mode == "selective" else 0
    plain = [block.norm_q, block.norm_ff, attn.out, up, down, *sum(attn.projection_layers(), []),
             *([attn.gate_out] if attn.mode == "selective" else []),
             *([block.norm_kv] if cross else [])]
    return ((block.norm_kv is not None) == cross and type(act) is torch.nn.GELU
            and act.approximate == "none"
            # plain layers: their parameters sit in their parameter dicts (_places)
            and all(type(m) in (torch.nn.Linear, torch.nn.LayerNorm) for m in plain)
            and all(n % 16 == 0 for n in (attn.dim, attn.head_dim, up.out_features, hidden))
            and all(p.dtype == torch.float32 and p.is_contiguous() for p in block.parameters()))


def stack_eligible(stack, tokens: Tensor) -> bool:
    """Whether `temporal_branch` / `social_stack` / `mode_stack` can run `stack` (a
    TemporalBranch, SocialEncoder or ModeQueryDecoder) on `tokens`: eager CPU fp32 inference
    (no autograd, eval mode: no dropout) with the library built, at least one block, and every
    block in the kernel's shapes (`_fits_branch`, checked once per module)."""
    return not torch.is_grad_enabled() and _stack_input(tokens) and _stack_fits(stack)


def _stack_fits(stack) -> bool:
    """`stack_eligible` without the input and autograd tests: eval mode, at least one block,
    every block in the kernel's shapes (checked once per module)."""
    if stack.training or not stack.blocks:
        return False
    fits = stack.__dict__.get("_native_fits")
    if fits is None:
        cross = stack.blocks[0].norm_kv is not None
        eps = {(block.norm_q.eps, block.norm_ff.eps) for block in stack.blocks}
        eps |= {(block.norm_kv.eps, block.norm_ff.eps) for block in stack.blocks if cross}
        fits = len(eps) == 1 and all(_fits_branch(block, cross) for block in stack.blocks)
        stack.__dict__["_native_fits"] = fits
    return fits


def _places(stack) -> list:
    """Where each parameter of `stack`'s blocks lives (its module and name), listed once per
    module: each call reads the parameter found in the module's parameter dict now, so a
    replaced or re-seated parameter is followed (and so is a dict torch.export swaps in
    while it traces: the dict itself is not kept)."""
    listed = stack.__dict__.get("_native_params")
    if listed is None:
        def places(*modules) -> list[tuple[torch.nn.Module | None, str]]:
            return [(m, name) for m in modules for name in ("weight", "bias")]

        listed = []
        for block in stack.blocks:
            attn = block.attn
            up, _, _, down = block.ffn
            # the projection's layers in the kernel's column order (`_stack_tensors`), up to 4
            query_side, context_side = attn.projection_layers()
            proj = [*query_side, *context_side, *[None] * (4 - len(query_side + context_side))]
            listed.append(places(block.norm_q) + [(m, "weight") for m in proj]
                          + [(m, "bias") for m in proj]
                          + places(attn.gate_out if attn.mode == "selective" else None)
                          + [(attn if attn.mode == "weighted" else None, "mix_logits")]
                          + places(attn.out, block.norm_ff, up, down, block.norm_kv))
        stack.__dict__["_native_params"] = listed
    return listed


def _stack_tensors(stack) -> list[Tensor | None]:
    """What a stack call reads, in the kernel's order: per block its `Block` fields (23, None
    for the fields the block has not), then the closing norm's weight and bias and a temporal
    branch's position embeddings and summary token (None for the spatial stacks). Every one is
    a parameter as its module holds it: the projection's layers are passed one by one (the
    kernel packs them side by side) and the weighted mode's mix as its logits (the kernel
    takes their softmax), so a graph passes its constants and computes nothing for the call."""
    def param(place) -> Tensor | None:
        module, name = place
        return None if module is None else module._parameters[name]

    tensors: list[Tensor | None] = []
    for block in _places(stack):
        tensors += map(param, block)
    norm = stack.norm._parameters
    branch = "summary" in stack._parameters
    tensors += [norm["weight"], norm["bias"],
                stack._parameters["pos"] if branch else None,
                stack._parameters["summary"] if branch else None]
    return tensors


def _stack_settings(stack, kind: str) -> tuple[list[int], list[float]]:
    """The stack's integer and float settings (kind, mode, widths; scale and epsilons), fixed
    per module (a module is always run as the same kind)."""
    settings = stack.__dict__.get("_native_settings")
    if settings is None:
        first = stack.blocks[0]
        attn = first.attn
        hidden = attn.gate_hidden if attn.mode == "selective" else 0
        settings = ([_KINDS[kind], BRANCH_MODES[attn.mode], attn.dim, attn.heads, attn.head_dim,
                     hidden, first.ffn[0].out_features, len(stack.blocks)],
                    [attn.scale, first.norm_q.eps, first.norm_ff.eps, stack.norm.eps])
        stack.__dict__["_native_settings"] = settings
    return settings


_BLOCK_FIELDS = len(_BranchBlock._fields_)
# the `Block` fields the kernel packs: the projection's layers and biases, out, up and down
_PACKED_FIELDS = tuple(i for i, (name, _) in enumerate(_BranchBlock._fields_)
                       if name.startswith(("proj_", "out_w", "up_w", "down_w")))
_CACHES: dict[tuple, Tensor] = {}  # packed-weight buffers by the addresses of what they pack
_KEPT_LIMIT = 32  # buffers (and graph plans) kept at most; the oldest go first


def _keep(kept: dict, key, value):
    """`kept[key] = value`, dropping the oldest entries beyond `_KEPT_LIMIT`."""
    kept[key] = value
    while len(kept) > _KEPT_LIMIT:
        del kept[next(iter(kept))]
    return value


def _packed_cache(key: tuple, floats: int) -> Tensor:
    """The buffer branch_kernel.c keeps packed weights in between calls for the weights at
    these addresses (behind a header with a hash of their contents, so a buffer whose weights
    changed, or whose addresses now hold other tensors, is repacked, never reused stale)."""
    cache = _CACHES.get(key)
    if cache is None or cache.numel() < floats:
        with torch.inference_mode(False):
            cache = _keep(_CACHES, key, torch.zeros(floats, dtype=torch.float32))
    return cache


def _check_weights(tensors: list[Tensor | None]) -> None:
    """The kernels read contiguous fp32 CPU weights (eligibility is checked once per module,
    so a network converted after its first call is caught here)."""
    odd = {(t.dtype, t.device.type) for t in tensors if t is not None
           and (t.dtype != torch.float32 or t.device.type != "cpu" or not t.is_contiguous())}
    if odd:
        raise TypeError(f"the network's weights include {sorted(map(str, odd))} tensors (or "
                        "non-contiguous ones) but its inputs are float32 CPU tensors: "
                        "net.float() (and .contiguous() weights) for these inputs, or inputs "
                        "of the network's dtype and device")


def _stack_problem(tokens: Tensor, valid: Tensor, context: Tensor | None,
             tensors: list[Tensor | None], ints: list[int],
             floats: list[float]) -> tuple[_Branch, list, tuple]:
    """The kernel's `Branch` for a stack call, what it points to (keep it alive through the
    call) and the cache key of its blocks. `tokens` and `context` need unit stride along D."""
    _check_weights(tensors)
    kind, mode, dim, heads, head_dim, hidden, ffn, layers = ints
    count = layers * _BLOCK_FIELDS
    addresses = _addresses(tensors)
    blocks = (ctypes.c_void_p * count)(*addresses[:count])  # layout of `Block[layers]`
    norm_w, norm_b, pos, summary = addresses[count:count + 4]
    problem = _Branch(
        tokens.shape[0], tokens.shape[1], dim, heads, head_dim, hidden, ffn, layers,
        2 * hidden + 3 * dim, 0, hidden, hidden + dim, hidden + 2 * dim, hidden + 3 * dim,
        mode, kind, *floats, tokens.data_ptr(), tokens.stride(0), tokens.stride(1),
        valid.data_ptr(), valid.stride(0), valid.stride(1), pos, summary, norm_w, norm_b,
        ctypes.cast(blocks, ctypes.POINTER(_BranchBlock)), _pointer(context),
        *((context.stride(0), context.stride(1), context.shape[1]) if context is not None
          else (0, 0, 0)))
    # the cache is found by what it packs (a graph may pass small tensors afresh every call)
    packed = [addresses[layer * _BLOCK_FIELDS + f] for layer in range(layers)
              for f in _PACKED_FIELDS]
    return problem, [blocks, tensors], tuple(packed)


def _require_library() -> None:
    if _load() is None:
        raise RuntimeError(f"mfp's C kernels are unavailable here ({_failure}); this graph "
                           "(an AOTInductor package exported with export.aoti.native_kernels"
                           "=true, or a compiled model) calls them: install a C compiler, or "
                           "export with export.aoti.native_kernels=false")


def _stack_out_shape(tokens: Tensor, ints: list[int]) -> tuple:
    """[N, D] for a temporal branch (its summary states), else [N, L, D]."""
    n, length, dim = tokens.shape[0], tokens.shape[1], ints[2]
    return (n, dim) if ints[0] == _KINDS["branch"] else (n, length, dim)


def _stack_call(tokens: Tensor, valid: Tensor, context: Tensor | None,
                tensors: list[Tensor | None], ints: list[int], floats: list[float]) -> Tensor:
    """One call of mfp_temporal_branch_forward: the stack's output, [N, D] for a temporal
    branch, else [N, L, D]."""
    _require_library()
    if tokens.stride(2) != 1:
        tokens = tokens.contiguous()
    if context is not None and context.stride(2) != 1:
        context = context.contiguous()
    valid = valid.to(torch.bool)
    problem, keep, key = _stack_problem(tokens, valid, context, tensors, ints, floats)
    out = tokens.new_empty(_stack_out_shape(tokens, ints))
    cache = _packed_cache(key, _library.mfp_stack_cache_floats(ctypes.byref(problem)))
    if _library.mfp_temporal_branch_forward(ctypes.byref(problem), out.data_ptr(),
                                            torch.get_num_threads(), cache.data_ptr(),
                                            cache.numel()):
        raise MemoryError("the attention-stack kernel could not allocate its scratch buffers")
    del keep  # alive until the kernel returned
    return out


# The stack and encoder calls as PyTorch operators, for graphs (`graph_kernels`): torch.export
# and torch.compile then keep each as one opaque node whose implementation is the same call.
def _operator(name: str, call, schema: str, fake):
    op = torch.library.custom_op(name, call, mutates_args=(), schema=schema)
    op.register_fake(fake)
    return op


def _stack_fake(tokens, valid, context, tensors, ints, floats):
    return tokens.new_empty(_stack_out_shape(tokens, ints))


attention_stack_op = _operator(
    "mfp::attention_stack", _stack_call, "(Tensor tokens, Tensor valid, Tensor? context, "
    "Tensor?[] tensors, int[] ints, float[] floats) -> Tensor", _stack_fake)


_graph_kernels = False


class graph_kernels:
    """Within this context, torch.export and torch.compile traces of mfp networks keep the
    stack and encoder kernels as the operators `mfp::attention_stack` / `mfp::encode_agents`
    (instead of the modules' composed operators). The library is built first; without it the
    context changes nothing. What a graph traced this way needs to run: this module imported
    (it registers the operators) and the library (`unavailable()` is None)."""

    def __enter__(self) -> graph_kernels:
        global _graph_kernels
        self.previous = _graph_kernels
        _graph_kernels = unavailable() is None
        return self

    def __exit__(self, *exc) -> None:
        global _graph_kernels
        _graph_kernels = self.previous


def _stack_input(x: Tensor) -> bool:
    """Whether the stack / encoder kernels can take `x`: as `eligible`, and also inside a
    trace under `graph_kernels` (which built the library first)."""
    if not _kernel_input(x):
        return False
    if _in_graph():
        return _graph_kernels and _library is not None
    return _load() is not None


def _run_stack(stack, tokens: Tensor, valid: Tensor, kind: str,
               context: Tensor | None = None) -> Tensor:
    """`stack`'s blocks and closing norm in one kernel call (an operator in a graph)."""
    tensors = _stack_tensors(stack)
    ints, floats = _stack_settings(stack, kind)
    if _in_graph():
        return attention_stack_op(tokens, valid, context, tensors, ints, floats)
    return _stack_call(tokens, valid, context, tensors, ints, floats)


def temporal_branch(branch, tokens: Tensor, valid: Tensor) -> Tensor:
    """`branch.forward(tokens, valid)` of a TemporalBranch in one kernel call (see
    branch_kernel.c): tokens [N, L, D] fp32 with unit stride along D, valid [N, L] bool ->
    the summary states [N, D]. Call only where `stack_eligible`."""
    return _run_stack(branch, tokens, valid, "branch")


def social_stack(encoder, nodes: Tensor, agent_mask: Tensor) -> Tensor:
    """`encoder.forward(nodes, agent_mask)` of a SocialEncoder in one kernel call: nodes
    [B, A, D] fp32 with unit stride along D, agent_mask [B, A] bool (every scene with at least
    one real agent) -> [B, A, D]. Call only where `stack_eligible`."""
    return _run_stack(encoder, nodes, agent_mask, "social")


def mode_stack(decoder, queries: Tensor, nodes: Tensor, agent_mask: Tensor) -> Tensor:
    """The blocks and closing norm of a ModeQueryDecoder in one kernel call: queries
    [B, K, D] (the learnt queries plus the anchor), nodes [B, A, D], agent_mask [B, A] bool
    (every scene with at least one real agent) -> E_a [B, K, D]. Call only where
    `stack_eligible`."""
    return _run_stack(decoder, queries, agent_mask, "cross", context=nodes)


# --- the per-agent encoder in one call (branch_kernel.c, mfp_encode_agents) -------------------


class _Encoder(ctypes.Structure):
    """The kernel's `Encoder` (branch_kernel.c), field for field."""

    _fields_ = [(name, ctypes.c_int64) for name in (
        "count", "steps", "features", "channels", "trend", "bins", "experts", "patches",
        "patch_len")] + [("hist", ctypes.c_void_p), ("h_batch", ctypes.c_int64),
                         ("h_row", ctypes.c_int64), ("valid", ctypes.c_void_p),
                         ("v_batch", ctypes.c_int64)] + [
        (name, ctypes.c_void_p) for name in ("embed1_w", "embed1_b", "embed2_w", "embed2_b",
                                             "dft", "parseval", "ac")] + [
        ("filter_eps", ctypes.c_float)] + [
        (name, ctypes.c_void_p) for name in ("gate_w", "gate_b", "mean_proj", "band_proj")] + [
        ("patch_stride", ctypes.c_int64)] + [
        (name, ctypes.c_void_p) for name in (
            "patch1_w", "patch1_b", "patch2_w", "patch2_b", "fuse1_w", "fuse1_b", "fuse2_w",
            "fuse2_b")] + [
        ("points", ctypes.POINTER(_Branch)), ("trends", ctypes.POINTER(_Branch))]

# the encoder's own integer settings (channels, trend, bins, experts, patches, patch length and
# stride) and a stack's (`_stack_settings`: kind, mode, dim, heads, head dim, gate width, FFN
# width, layers; scale and three epsilons)
_ENCODER_INTS, _STACK_INTS, _STACK_FLOATS = 7, 8, 4
# the encoder's own tensors, in `_Encoder`'s pointer order
_ENCODER_TENSORS = ("embed1_w", "embed1_b", "embed2_w", "embed2_b", "dft", "parseval", "ac",
                    "gate_w", "gate_b", "mean_proj", "band_proj", "patch1_w", "patch1_b",
                    "patch2_w", "patch2_b", "fuse1_w", "fuse1_b", "fuse2_w", "fuse2_b")


def _plain_mlp(mlp) -> bool:
    first, _, second = mlp
    return all(type(m) is torch.nn.Linear and m.weight.dtype == torch.float32
               and m.weight.is_contiguous() and m.bias is not None for m in (first, second))


def encoder_eligible(net, feats: Tensor) -> bool:
    """Whether `encode_agents` can run `net.encode_agents` (an MFPNet) on `feats`: both
    temporal branches in the stack kernel's shapes (`stack_eligible`), the embedding, trend
    and fusion MLPs plain fp32 Linears, channels a whole number of 16-lane vectors, and the
    MoE filter (or none) within the kernel's fixed buffers (checked once per network)."""
    return not torch.is_grad_enabled() and _stack_input(feats) and _encoder_fits(net)


def _encoder_fits(net) -> bool:
    """`encoder_eligible` without the input and autograd tests."""
    temporal = net.temporal
    if not _stack_fits(temporal.points) or (
            temporal.trends is not None and not _stack_fits(temporal.trends)):
        return False
    fits = net.__dict__.get("_native_encoder_fits")
    if fits is None:
        from mfp.model.frequency import MoEFrequencyFilter

        filt = net.filter
        channels = net.embed.mlp[2].out_features
        fits = (_plain_mlp(net.embed.mlp) and _plain_mlp(temporal.fuse)
                and (temporal.patcher is None or _plain_mlp(temporal.patcher.mlp))
                and channels % 16 == 0 and channels <= 512
                and channels == temporal.points.pos.shape[1]
                and (isinstance(filt, torch.nn.Identity) or (
                    isinstance(filt, MoEFrequencyFilter) and filt.bins <= 64
                    and filt.num_experts <= 16 and type(filt.gate) is torch.nn.Linear)))
        net.__dict__["_native_encoder_fits"] = fits
    return fits


def _encoder_inputs(net) -> tuple[list[Tensor | None], list[int], list[float]]:
    """The encoder call's tensors (its own, `_ENCODER_TENSORS`, then the points and the trends
    branch's `_stack_tensors`), integer settings (channels, trend, bins, experts, patches,
    patch length and stride, the points branch's then the trends branch's settings) and float
    settings (the filter's epsilon, then the branches')."""
    from mfp.model.frequency import MoEFrequencyFilter

    temporal, filt = net.temporal, net.filter
    patcher = temporal.patcher
    moe = isinstance(filt, MoEFrequencyFilter)
    embed1, _, embed2 = net.embed.mlp
    fuse1, _, fuse2 = temporal.fuse
    patch1, patch2 = (patcher.mlp[0], patcher.mlp[2]) if patcher is not None else (None, None)

    def wb(layer) -> list[Tensor | None]:
        return [None, None] if layer is None else [layer.weight, layer.bias]

    own = [*wb(embed1), *wb(embed2),
           *([filt.dft, filt.parseval, filt.ac, *wb(filt.gate), filt.mean_projection,
              filt.band_projections] if moe else [None] * 7),
           *wb(patch1), *wb(patch2), *wb(fuse1), *wb(fuse2)]
    p_ints, p_floats = _stack_settings(temporal.points, "branch")
    ints = [temporal.points.pos.shape[1], int(temporal.trends is not None),
            filt.bins if moe else 0, filt.num_experts if moe else 0,
            patcher.num_patches if patcher is not None else 0,
            patcher.patch_len if patcher is not None else 0,
            patcher.stride if patcher is not None else 0, *p_ints]
    floats = [filt.eps if moe else 0.0, *p_floats]
    tensors = own + _stack_tensors(temporal.points)
    if temporal.trends is not None:
        t_ints, t_floats = _stack_settings(temporal.trends, "branch")
        ints += t_ints
        floats += t_floats
        tensors += _stack_tensors(temporal.trends)
    return tensors, ints, floats


_Flat = tuple[list, list, list]  # (tensors, ints, floats) of a call, or of one part of it


def _take_stacks(rest: _Flat, count: int) -> tuple[list[_Flat], _Flat]:
    """The first `count` stacks' parts of the flat lists `rest` (each stack: its layers'
    `Block` fields, norm, pos and summary; `_stack_settings`' ints and floats, the layer count
    last of the ints) and what follows them."""
    tensors, ints, floats = rest
    stacks = []
    for _ in range(count):
        n = ints[_STACK_INTS - 1] * _BLOCK_FIELDS + 4
        stacks.append((tensors[:n], ints[:_STACK_INTS], floats[:_STACK_FLOATS]))
        tensors, ints, floats = tensors[n:], ints[_STACK_INTS:], floats[_STACK_FLOATS:]
    return stacks, (tensors, ints, floats)


def _encoder_parts(tensors, ints, floats) -> tuple[_Flat, list[_Flat], _Flat]:
    """The encoder's own part of flat lists that start with `_encoder_inputs`, its branches'
    parts (points, then trends where it has them) and what follows them."""
    own = (tensors[:len(_ENCODER_TENSORS)], ints[:_ENCODER_INTS], floats[:1])
    branches, rest = _take_stacks((tensors[len(_ENCODER_TENSORS):], ints[_ENCODER_INTS:],
                                   floats[1:]), 1 + ints[1])  # ints[1]: the trend branch
    return own, branches, rest


def _encoder_problem(feats: Tensor, valid: Tensor, tensors: list[Tensor | None],
                     ints: list[int], floats: list[float]) -> tuple[_Encoder, list, tuple]:
    """The kernel's `Encoder` for `feats` [N, T_h, F] (unit stride along F) and `valid`
    [N, T_h] bool (contiguous), what it points to (keep it alive through the call) and the
    cache key of its weights. The flat lists may go on past the encoder's part (the network
    call's do)."""
    (own, own_ints, own_floats), branches, _ = _encoder_parts(tensors, ints, floats)
    _check_weights(own)  # (the branches': `_stack_problem`)
    n, steps, features = feats.shape
    channels, trend, bins, experts, patches, patch_len, stride = own_ints
    dummy = feats.new_empty(0, 1, channels)  # the branches read their tokens from the encoder
    points, keep_p, key_p = _stack_problem(dummy, valid[:0], None, *branches[0])
    points.length = steps
    trends = keep_t = None
    key_t: tuple = ()
    if trend:
        trends, keep_t, key_t = _stack_problem(dummy, valid[:0], None, *branches[1])
        trends.length = patches
    addresses = _addresses(own)
    (embed1_w, embed1_b, embed2_w, embed2_b, dft, parseval, ac, gate_w, gate_b, mean_proj,
     band_proj, *mlps) = addresses
    problem = _Encoder(
        n, steps, features, channels, trend, bins, experts, patches, patch_len,
        feats.data_ptr(), feats.stride(0), feats.stride(1), valid.data_ptr(), valid.stride(0),
        embed1_w, embed1_b, embed2_w, embed2_b, dft, parseval, ac, own_floats[0], gate_w, gate_b,
        mean_proj, band_proj, stride, *mlps,
        ctypes.pointer(points), ctypes.pointer(trends) if trends is not None else None)
    own_packed = (embed1_w, embed2_w, dft, *mlps[0::2])  # the weights it packs
    return problem, [points, trends, keep_p, keep_t], ("encoder", *own_packed, *key_p, *key_t)


def _encoder_call(feats: Tensor, valid: Tensor, tensors: list[Tensor | None], ints: list[int],
                  floats: list[float]) -> Tensor:
    """One call of mfp_encode_agents: every agent's temporal node [N, D]."""
    _require_library()
    if feats.stride(2) != 1:
        feats = feats.contiguous()
    valid = valid.to(torch.bool)
    if not valid.is_contiguous():
        valid = valid.contiguous()
    problem, keep, key = _encoder_problem(feats, valid, tensors, ints, floats)
    out = feats.new_empty(feats.shape[0], ints[0])
    cache = _packed_cache(key, _library.mfp_encoder_cache_floats(ctypes.byref(problem)))
    if _library.mfp_encode_agents(ctypes.byref(problem), out.data_ptr(),
                                  torch.get_num_threads(), cache.data_ptr(), cache.numel()):
        raise MemoryError("the agent-encoder kernel could not allocate its scratch buffers")
    del keep
    return out


def _encoder_fake(feats, valid, tensors, ints, floats):
    return feats.new_empty(feats.shape[0], ints[0])


encode_agents_op = _operator(
    "mfp::encode_agents", _encoder_call, "(Tensor feats, Tensor valid, Tensor?[] tensors, "
    "int[] ints, float[] floats) -> Tensor", _encoder_fake)


def encode_agents(net, feats: Tensor, steps_valid: Tensor) -> Tensor:
    """`net.encode_agents(feats, steps_valid)` of an MFPNet in one kernel call (an operator in a
    graph): feats [N, T_h, F] fp32, steps_valid [N, T_h] bool -> temporal nodes [N, D]. Call
    only where `encoder_eligible`."""
    tensors, ints, floats = _encoder_inputs(net)
    if _in_graph():
        return encode_agents_op(feats, steps_valid, tensors, ints, floats)
    return _encoder_call(feats, steps_valid, tensors, ints, floats)


# --- the whole network in one call (branch_kernel.c, mfp_trunk_forward) -----------------------


class _Trunk(ctypes.Structure):
    """The kernel's `Trunk` (branch_kernel.c), field for field."""

    _fields_ = [("encoder", ctypes.POINTER(_Encoder)), ("social", ctypes.POINTER(_Branch)),
                ("modes", ctypes.POINTER(_Branch))] + [
        (name, ctypes.c_int64) for name in ("scenes", "agents", "num_modes", "t_f", "types")] + [
        (name, ctypes.c_void_p) for name in (
            "agent_type", "agent_mask", "hist", "hist_mask", "type_embed", "target_embed",
            "queries", "horizon")] + [
        (name, ctypes.c_void_p * 3) for name in ("head1_w", "head1_b", "head2_w", "head2_b")] + [
        (name, ctypes.c_void_p) for name in ("offset1_w", "offset1_b", "offset2_w",
                                             "offset2_b")] + [
        ("cv_window", ctypes.c_int64), ("speed_scaled", ctypes.c_int32),
        ("speed_floor", ctypes.c_float)]

_TRUNK_INTS = 5  # modes K, T_f, agent types, cv window (0: no anchor), speed-scaled offsets


def trunk_eligible(net, hist: Tensor) -> bool:
    """Whether `trunk` can run `net.forward` (an MFPNet) on histories `hist`: the encoder and
    both spatial stacks in the kernels' shapes (`encoder_eligible`, `stack_eligible`), the
    head's (and any shared offset's) MLPs plain fp32 Linears, and F >= 4 (the anchor reads the
    velocity features 2:4) where the network anchors on constant velocity."""
    # (the input and autograd tests once, for every part)
    if torch.is_grad_enabled() or not _stack_input(hist):
        return False
    _follow_replaced_modules(net)
    if not (_encoder_fits(net) and _stack_fits(net.social) and _stack_fits(net.modes)):
        return False
    fits = net.__dict__.get("_native_trunk_fits")
    if fits is None:
        head, dim = net.head, net.social.blocks[0].attn.dim
        mlps = [head.traj, head.vel, head.score,
                *([net.shared_offset] if net.shared_offset is not None else [])]
        fits = (all(_plain_mlp(m) and m[0].in_features == dim and m[0].out_features == dim
                    for m in mlps)
                and type(net.type_embed) is torch.nn.Embedding
                and net.type_embed.weight.dtype == torch.float32
                and net.type_embed.weight.is_contiguous() and net.type_embed.max_norm is None
                and net.modes.queries.is_contiguous()
                and dim == net.temporal.points.pos.shape[1]
                and (not net.cv_anchor or net.in_features >= 4))
        net.__dict__["_native_trunk_fits"] = fits
    return fits


def _trunk_inputs(net) -> tuple[list[Tensor | None], list[int], list[float]]:
    """The trunk call's tensors (the encoder's, `_encoder_inputs`, both spatial stacks'
    `_stack_tensors`, then its own: the type embedding, the target flag, the mode queries, the
    horizon, the head's first layers' weights and biases (traj, vel, score), its second
    layers' weights and biases, and the shared offset MLP's four (None without one)), integer
    settings (the encoder's, the social stack's, the mode stack's, then `_TRUNK_INTS`) and
    float settings (the encoder's, both stacks', the speed floor)."""
    tensors, ints, floats = _encoder_inputs(net)
    for stack, kind in ((net.social, "social"), (net.modes, "cross")):
        s_ints, s_floats = _stack_settings(stack, kind)
        tensors += _stack_tensors(stack)
        ints += s_ints
        floats += s_floats
    head, offset = net.head, net.shared_offset
    mlps = (head.traj, head.vel, head.score)
    tensors += [net.type_embed.weight, net.target_embed, net.modes.queries, net.horizon,
                *(m[0].weight for m in mlps), *(m[0].bias for m in mlps),
                *(m[2].weight for m in mlps), *(m[2].bias for m in mlps),
                *((offset[0].weight, offset[0].bias, offset[2].weight, offset[2].bias)
                  if offset is not None else (None,) * 4)]
    floor = net.offset_speed_floor
    ints += [net.num_modes, net.t_f, net.type_embed.num_embeddings,
             net.cv_window if net.cv_anchor else 0, int(net.cv_anchor and floor is not None)]
    floats.append(0.0 if floor is None else float(floor))
    return tensors, ints, floats


class _TrunkBatch(ctypes.Structure):
    """The kernel's `TrunkBatch` (branch_kernel.c), field for field."""

    _fields_ = [(name, ctypes.c_int64) for name in ("scenes", "agents", "steps", "features")] + [
        (name, ctypes.c_void_p) for name in ("feats", "hist", "hist_mask", "agent_mask",
                                             "agent_type")]


def _stack_slots(problem: _Branch, keep: list) -> list[tuple[object, str | int]]:
    """Where `_stack_problem`'s structures hold each of its tensors' addresses (a ctypes array
    and index, or a structure and field), in the order of `_stack_tensors`."""
    blocks = keep[0]
    return [(blocks, j) for j in range(len(blocks))] + [
        (problem, name) for name in ("norm_w", "norm_b", "pos", "summary")]


class _TrunkPlan:
    """A trunk call's structures for one network's weights and settings, built once: the
    kernel's `Trunk` with its encoder and stacks, the tensors they point to (kept alive, so the
    addresses stay theirs) and the packed-weight cache. A call only reads them (the batch goes
    in its own `TrunkBatch`), so concurrent calls can share a plan; `rebind` re-points it at
    tensors that moved (under `lock`)."""

    def __init__(self, tensors: list[Tensor | None], ints: list[int],
                 floats: list[float]) -> None:
        _, _, after_encoder = _encoder_parts(tensors, ints, floats)
        (social_part, modes_part), (own, own_ints, own_floats) = _take_stacks(after_encoder, 2)
        _check_weights(own)  # (the encoder's and the stacks': their problems)
        modes_k, t_f, types, cv_window, speed_scaled = own_ints
        empty = torch.empty(0, 1, social_part[1][2])  # [0, 1, D]
        no_valid = torch.empty(0, 1, dtype=torch.bool)
        encoder, keep_e, _ = _encoder_problem(torch.empty(0, 1, 1), no_valid, tensors, ints,
                                              floats)
        social, keep_s, _ = _stack_problem(empty, no_valid, None, *social_part)
        modes, keep_m, _ = _stack_problem(empty, no_valid, empty, *modes_part)
        address = _addresses(own)
        type_embed, target, queries, horizon, *heads = address[:16]
        head1_w, head1_b, head2_w, head2_b = ((ctypes.c_void_p * 3)(*heads[j:j + 3])
                                              for j in range(0, 12, 3))
        trunk = _Trunk(
            ctypes.pointer(encoder), ctypes.pointer(social), ctypes.pointer(modes), 0, 0,
            modes_k, t_f, types, 0, 0, 0, 0, type_embed, target, queries, horizon, head1_w,
            head1_b, head2_w, head2_b, *address[16:], cv_window, speed_scaled, own_floats[0])
        points, trends, keep_p, keep_t = keep_e
        self.slots = ([(encoder, name) for name in _ENCODER_TENSORS]
                      + _stack_slots(points, keep_p)
                      + (_stack_slots(trends, keep_t) if trends is not None else [])
                      + _stack_slots(social, keep_s) + _stack_slots(modes, keep_m)
                      + [(trunk, name) for name in ("type_embed", "target_embed", "queries",
                                                    "horizon")]
                      # (a field's array read back from the structure shares its memory)
                      + [(getattr(trunk, name), j) for name in ("head1_w", "head1_b",
                                                                "head2_w", "head2_b")
                         for j in range(3)]
                      + [(trunk, name) for name in ("offset1_w", "offset1_b", "offset2_w",
                                                    "offset2_b")])
        self.trunk, self.modes_k, self.t_f, self.types = trunk, modes_k, t_f, types
        self.keep = [encoder, social, modes, keep_e, keep_s, keep_m]
        self.tensors = tensors
        self.addresses = _addresses(tensors)
        self.lock = threading.Lock()
        self.caches: dict[tuple[int, int], Tensor] = {}  # by (T_h, F): the packed embedding
        # and DFT follow them

    def rebind(self, tensors: list[Tensor | None], addresses: list[int]) -> None:
        """Point the structures at `tensors` (the same settings; some moved: a graph may
        materialise its small constants afresh on every call)."""
        for at, (new, old) in enumerate(zip(addresses, self.addresses, strict=True)):
            if new != old:
                obj, key = self.slots[at]
                if isinstance(key, int):
                    obj[key] = new
                else:
                    setattr(obj, key, new)
        self.tensors, self.addresses = tensors, addresses

    def run(self, feats: Tensor, hist: Tensor, hist_mask: Tensor, agent_mask: Tensor,
            agent_type: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """traj, vel [B, K, T_f, 2] and logits [B, K] for the batch: feats and hist
        [B, A, T_h, F] fp32 (the embedding's input and the raw history, the same tensor
        without input scaling), hist_mask [B, A, T_h] and agent_mask [B, A] bool, agent_type
        [B, A] int64, all contiguous."""
        b, a, steps, features = feats.shape
        batch = _TrunkBatch(b, a, steps, features, feats.data_ptr(), hist.data_ptr(),
                            hist_mask.data_ptr(), agent_mask.data_ptr(), agent_type.data_ptr())
        cache = self.caches.get((steps, features))
        if cache is None:
            with torch.inference_mode(False):
                cache = torch.zeros(_library.mfp_trunk_cache_floats(ctypes.byref(self.trunk),
                                                                    ctypes.byref(batch)))
            self.caches[steps, features] = cache
        traj = feats.new_empty(b, self.modes_k, self.t_f, 2)
        vel = feats.new_empty(b, self.modes_k, self.t_f, 2)
        logits = feats.new_empty(b, self.modes_k)
        status = _library.mfp_trunk_forward(
            ctypes.byref(self.trunk), ctypes.byref(batch), traj.data_ptr(), vel.data_ptr(),
            logits.data_ptr(), torch.get_num_threads(), cache.data_ptr(), cache.numel())
        if status == 2:
            raise IndexError(f"agent_type holds a value outside 0..{self.types - 1} (the rows "
                             "of the network's type embedding, mfp.data.batch.AGENT_TYPES)")
        if status:
            raise MemoryError("the network kernel could not allocate its scratch buffers")
        return traj, vel, logits


_PLANS: dict[tuple, _TrunkPlan] = {}  # graph calls' plans, by their settings


def _trunk_call(feats: Tensor, hist: Tensor, hist_mask: Tensor, agent_mask: Tensor,
                agent_type: Tensor, tensors: list[Tensor | None], ints: list[int],
                floats: list[float]) -> tuple[Tensor, Tensor, Tensor]:
    """One call of mfp_trunk_forward for a graph (`mfp::trunk`): the plan for these settings,
    built on the first call and re-pointed at whichever tensors moved since the last (an
    AOTInductor package passes its small constants as fresh tensors on every call; its
    matrices stay put)."""
    _require_library()
    key = (*ints, *floats)
    addresses = _addresses(tensors)
    plan = _PLANS.get(key)
    if plan is None:
        plan = _keep(_PLANS, key, _TrunkPlan(tensors, ints, floats))
    inputs = _trunk_batch(feats, hist, hist_mask, agent_mask, agent_type)
    with plan.lock:  # another thread's call may re-point the shared plan
        if addresses != plan.addresses:
            plan.rebind(tensors, addresses)
        return plan.run(*inputs)


def _trunk_batch(feats, hist, hist_mask, agent_mask, agent_type) -> tuple[Tensor, ...]:
    """The batch's tensors as the kernel reads them: contiguous, masks bool, types int64."""
    return (feats.contiguous(), hist.contiguous(), hist_mask.to(torch.bool).contiguous(),
            agent_mask.to(torch.bool).contiguous(), agent_type.to(torch.int64).contiguous())


def _trunk_fake(feats, hist, hist_mask, agent_mask, agent_type, tensors, ints, floats):
    b, k, t_f = feats.shape[0], ints[-_TRUNK_INTS], ints[-_TRUNK_INTS + 1]
    return feats.new_empty(b, k, t_f, 2), feats.new_empty(b, k, t_f, 2), feats.new_empty(b, k)


trunk_op = _operator(
    "mfp::trunk", _trunk_call, "(Tensor feats, Tensor hist, Tensor hist_mask, "
    "Tensor agent_mask, Tensor agent_type, Tensor?[] tensors, int[] ints, float[] floats) "
    "-> (Tensor, Tensor, Tensor)", _trunk_fake)


# each network's kept plan, its sources and their addresses (outside the module, so copies and
# pickles of it carry none)
_EAGER_PLANS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _sources(net) -> list[tuple[dict, str]]:
    """Every parameter and buffer of `net`, as the (dict, name) it is found at: what a kept
    plan checks the addresses of."""
    return [(d, name) for m in net.modules() for d in (m._parameters, m._buffers)
            for name in d]


def _source_addresses(sources: list[tuple[dict, str]]) -> list[int]:
    """The address of the tensor each (dict, name) of `_sources` holds now."""
    return [0 if (t := d[name]) is None else t.data_ptr() for d, name in sources]


def _structure(net) -> tuple[list[tuple[dict, str]], list[torch.nn.Module | None]]:
    """Every submodule of `net`: where it is found (its parent's module dict and its name) and
    the module found there now."""
    places = [(m._modules, name) for m in net.modules() for name in m._modules]
    return places, [d[name] for d, name in places]


def _follow_replaced_modules(net) -> None:
    """Where a submodule of `net` was replaced since its plan was built (`net.head.traj =
    MLP(...)`), forget the plan and every kernel fact cached on the network's modules (their
    eligibility, parameter places and settings), so they are found again for the modules it
    has now."""
    kept = _EAGER_PLANS.get(net)
    if kept is None:
        return
    places, children = kept[2]
    try:  # (list equality tests identity first: one C loop)
        if [d[name] for d, name in places] == children:
            return
    except KeyError:  # a submodule deleted
        pass
    for module in net.modules():
        for key in [k for k in module.__dict__ if k.startswith("_native_")]:
            del module.__dict__[key]
    del _EAGER_PLANS[net]


def _eager_plan(net) -> _TrunkPlan:
    """`net`'s plan, rebuilt where any parameter or buffer of the network now has another
    address than when it was built (replaced, `.data` swapped, moved, reloaded with
    assign=True). Contents changed in place keep the addresses, and the kernel sees them: it
    reads the weights where they are, and repacks where their hash changed."""
    kept = _EAGER_PLANS.get(net)
    if kept is not None:
        sources, addresses, _, plan = kept
        if _source_addresses(sources) == addresses:
            return plan
    plan = _TrunkPlan(*_trunk_inputs(net))
    sources = _sources(net)
    _EAGER_PLANS[net] = (sources, _source_addresses(sources), _structure(net), plan)
    return plan


def trunk(net, batch) -> dict[str, Tensor]:
    """`net.forward(batch)` of an MFPNet in one kernel call (an operator in a graph):
    {'traj' [B, K, T_f, 2], 'vel' [B, K, T_f, 2], 'logits' [B, K]}. Call only where
    `trunk_eligible(net, batch.hist)`."""
    hist = batch.hist
    feats = hist if net.input_scale is None else hist / net.input_scale
    if _in_graph():
        traj, vel, logits = trunk_op(feats, hist, batch.hist_mask, batch.agent_mask,
                                     batch.agent_type, *_trunk_inputs(net))
    else:
        traj, vel, logits = _eager_plan(net).run(*_trunk_batch(
            feats, hist, batch.hist_mask, batch.agent_mask, batch.agent_type))
    return {"traj": traj, "vel": vel, "logits": logits}
