"""Where the model runs: ``--device cpu|cuda|cuda:N|auto`` for train, score, predict and evaluate.

Data stay on the CPU (features, collation, score files); a batch is copied to the device just before
the forward and the outputs come back just after, so everything around the model is device-blind.
The training forward may run under bf16 autocast (``mixed_precision``), on CUDA or on a CPU; the
losses and the uncertainty formulas stay in float32, where the evidential terms (digamma,
log-gamma, small variances) need the precision. On CUDA the hand-written edge-embedding node runs in
float32; on a CPU it gives way to the plain layers under autocast (bf16 there was the faster of the
two, ``model.embedding._train_path``). A CPU pays only with native bf16 (AVX512-BF16 or AMX:
1.3-1.4x per training step measured on a Zen 4, docs/results/training-speed.md); on an AVX2 CPU
bf16 is emulated and slower than float32.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator

import torch
from torch import Tensor

from storage.errors import InputError

DEVICES = "cpu, cuda, cuda:N or auto"


def flush_denormals() -> bool:
    """Treat subnormal floats (below ~1.2e-38 in float32) as zero on this process's CPU (x86 FTZ/DAZ).

    Early in training some gradients and Adam moments fall that low, and an x86 core computes on them
    10-100x slower: one backward GEMM of the local encoder ran at 7 instead of 58 GFLOP/s, ~6 % of an
    Av1- or ETH/UCY-sized training step (docs/results/training-speed.md). Values that small carry
    nothing a float32 sum keeps. Returns False where the CPU cannot do it (nothing changes then).
    For the whole of a dedicated process (the CLI, experiment workers, DDP ranks); library code
    uses :func:`flushed_denormals`."""
    return bool(torch.set_flush_denormal(True))


def denormals_flushed() -> bool:
    """Whether this thread flushes subnormal float32 values to zero (a one-element product runs on
    the calling thread)."""
    return float(torch.tensor([1e-39], dtype=torch.float32) * 1.0) == 0.0


@contextlib.contextmanager
def flushed_denormals() -> Iterator[bool]:
    """:func:`flush_denormals` on this thread for the block, then back to what it was: library
    callers (a server, a test process with Hypothesis, which refuses to run without subnormals)
    keep IEEE floats outside it. Threads created inside the block inherit the setting and keep it."""
    was = denormals_flushed()
    ok = flush_denormals()
    try:
        yield ok
    finally:
        if ok and not was:
            torch.set_flush_denormal(False)


def resolve_device(name: str | torch.device | None) -> torch.device:
    """``None``/``"cpu"`` -> CPU; ``"auto"`` -> CUDA when available; ``"cuda[:N]"`` -> that GPU,
    with a clear error (field ``device``) when PyTorch sees none."""
    if isinstance(name, torch.device):
        return name
    if name in (None, "", "cpu"):
        return torch.device("cpu")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(None, f"unknown device {name!r} (choose {DEVICES})", "device") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(None, f"device {name!r} asked for, but this PyTorch build sees no CUDA GPU "
                                   f"(torch {torch.__version__}); use --device cpu", "device")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(None, f"device {name!r}: only {torch.cuda.device_count()} GPU(s) visible", "device")
    elif dev.type != "cpu":
        raise InputError(None, f"unsupported device {name!r} (choose {DEVICES})", "device")
    return dev


def model_device(model: torch.nn.Module) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


def autocast(device: torch.device, mixed_precision: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast of a forward on ``device`` (CUDA or CPU) when asked for; float32 otherwise."""
    if mixed_precision and device.type in ("cuda", "cpu"):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 in hardware (oneDNN's check: AVX512-BF16 or AMX), i.e. whether
    ``mixed_precision`` can pay on it."""
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _map_tensors(obj, fn):
    """``fn`` applied to every tensor of ``obj`` (a tensor, a dataclass of tensors, a tuple of those)."""
    if isinstance(obj, Tensor):
        return fn(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{f.name: _map_tensors(getattr(obj, f.name), fn)
                                           for f in dataclasses.fields(obj) if f.init})
    if isinstance(obj, tuple):
        return tuple(_map_tensors(o, fn) for o in obj)
    return obj


def _cpu_float(t: Tensor) -> Tensor:
    if t.is_floating_point() and t.dtype not in (torch.float32, torch.float64):
        t = t.float()
    return t if t.device.type == "cpu" else t.cpu()


def to_cpu_float(obj):
    """``obj``'s tensors on the CPU with low-precision floating ones in float32 (what the score files
    and metrics expect); CPU float32/float64 tensors are returned as they are."""
    return _map_tensors(obj, _cpu_float)


def float32(obj):
    """``obj``'s floating tensors cast to float32, on their device (autocast outputs before the losses)."""
    return _map_tensors(obj, lambda t: t.float() if t.is_floating_point() and t.dtype != torch.float32 else t)


def encode_decode(model: torch.nn.Module, batch, mixed_precision: bool = False):
    """``(local, global, DecoderOutput)`` of a CPU batch, computed on the model's device, returned
    on the CPU in float32 (the decoder heads always run in float32)."""
    dev = model_device(model)
    b = batch if dev.type == "cpu" else batch.to(dev)
    with autocast(dev, mixed_precision):
        local, glob = model.encode(b)
    out = model.decode(b, local.float(), glob.float())
    return to_cpu_float((local, glob, out))
