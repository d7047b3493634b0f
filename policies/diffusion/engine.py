"""Batched inference engine for the U-Net body: channels-last convolutions + fused C kernels.

Why: in batched evaluation (hundreds of episodes planned together) the frozen TorchScript body
spends much of its time outside the convolutions — GroupNorm, Mish, FiLM and residual adds,
each its own ATen pass over the activations — and oneDNN runs the (B, C, L) convolutions below
its matmul rate. This engine keeps every activation channels-last, ``(B, C, 1, L)`` in
``torch.channels_last`` (memory order (B, L, C)), where oneDNN's convolutions run near the
machine's matmul rate, and does GroupNorm → Mish → FiLM / + residual in one C call per block
(:file:`kernels.c`).

The C sources are compiled at first use with the system's C compiler (``$CC``, else ``cc``),
``-O3 -march=native -ffast-math`` (compile only, never at link), into the per-user kernel
cache by :mod:`core.cbuild`, keyed by the sources, the flags, the compiler's version and what
``-march=native`` resolves to on this CPU — so a cache shared between different machines never
hands one a library built for another. Nothing is downloaded. Without a compiler (or with
``DISCO_FUSED_KERNELS=0``) :func:`load_kernels` returns None, says why in
:func:`kernel_status`, and the sampler keeps the TorchScript path: same samples, slower.
On a CPU with AVX-512 the output pass (normalise, Mish, FiLM, residual) is written with
intrinsics for rows of a multiple of 16 channels — Mish is the kernel's main cost and the
compiler's own vectorisation of it is slower; ``DISCO_FUSED_KERNELS=portable``
builds the plain C path the compiler vectorises instead (tested equal, too).

The engine is exact to float32 rounding: it computes the same functions as
:class:`~policies.diffusion.modeling.UnetBody` (tested equal within 1e-5 on several network
shapes); Mish's exponential is a degree-6 polynomial with relative error < 2e-7.
"""

from __future__ import annotations

import ctypes
import platform
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from core import cbuild
from core.settings import SettingsError, env_name, get_settings
from policies.diffusion.modeling import (
    ConditionalResidualBlock1D,
    Conv1dBlock,
    UnetBody,
)

SOURCE = Path(__file__).with_name("kernels.c")
#: Every C source of the library: the fused kernels, and the batch-1 reverse loop built on them
#: (:mod:`policies.diffusion.loop`).
SOURCES: tuple[Path, ...] = (SOURCE, Path(__file__).with_name("loop.c"))
LIBRARY = "disco_kernels"  # the cached file's name: disco_kernels_<key>.so
#: Link flags: never -ffast-math here (it would turn on flush-to-zero process-wide).
LINK_FLAGS = ("-lm",)
CL = torch.channels_last
MAX_CHANNELS = 4096  # DISCO_MAX_CHANNELS in kernels.c
_LOCK = threading.Lock()
_STATE: dict[str, object] = {}


class EngineError(RuntimeError):
    """A network the engine cannot run (unsupported layer arguments) or a kernel failure."""


def _flags() -> list[str]:
    """Compile flags (compile only: :mod:`core.cbuild` links with :data:`LINK_FLAGS`)."""
    flags = ["-O3", "-march=native", "-ffast-math", "-fPIC"]
    if platform.machine() in ("x86_64", "AMD64"):
        # 16-wide AVX-512 where the CPU has it (GCC defaults to 256-bit vectors there)
        flags.append("-mprefer-vector-width=512")
    if _mode() == "portable":  # no AVX-512 intrinsics even where the CPU has them
        flags.append("-DDISCO_PORTABLE")
    return flags


def _mode() -> str:
    """``DISCO_FUSED_KERNELS`` (:mod:`core.settings`): ``native`` (``1``, the default: the best
    path this CPU has), ``portable`` (the plain C path the compiler vectorises), ``off`` (``0``:
    no kernels, TorchScript). A bad value is an :class:`EngineError` naming it."""
    try:
        return get_settings().fused_kernels
    except SettingsError as exc:
        raise EngineError(str(exc)) from None


def load_kernels() -> ctypes.CDLL | None:
    """The compiled kernel library (built and cached on first use), or None if unavailable."""
    with _LOCK:
        if "lib" in _STATE:
            return _STATE["lib"]  # type: ignore[return-value]
        lib, status = None, "unavailable"
        try:
            if _mode() == "off":
                raise EngineError(f"disabled by {env_name('fused_kernels')}")
            lib = cbuild.load_library(LIBRARY, SOURCES, _flags(), LINK_FLAGS)
            path = lib._name
            fn = lib.disco_group_norm_mish
            i64, p = ctypes.c_int64, ctypes.c_void_p
            fn.argtypes = [p, p, i64, i64, i64, i64, ctypes.c_float, p, p, p, p, i64, p]
            fn.restype = ctypes.c_int
            for name in ("disco_exp", "disco_mish"):
                getattr(lib, name).argtypes = [ctypes.c_float]
                getattr(lib, name).restype = ctypes.c_float
            lib.disco_mish_array.argtypes = [p, p, i64]
            lib.disco_mish_array.restype = None
            lib.disco_loop_vector_lanes.argtypes = []
            lib.disco_loop_vector_lanes.restype = i64
            lib.disco_op_fields.argtypes = []
            lib.disco_op_fields.restype = i64
            lib.disco_unet_forward.argtypes = [p, i64, p, i64, p, i64, i64, p, p, p]
            lib.disco_unet_forward.restype = ctypes.c_int
            lib.disco_reverse_loop.argtypes = [
                *(p, i64, p, i64, p, i64, i64, i64, p, p, i64, p, p, p, p, i64, i64, p, p, i64),
                ctypes.c_float,
            ]
            lib.disco_reverse_loop.restype = ctypes.c_int
            lib.disco_kernel_path.argtypes = []
            lib.disco_kernel_path.restype = ctypes.c_char_p
            kind = lib.disco_kernel_path().decode()
            lanes = lib.disco_loop_vector_lanes()
            status = f"fused C kernels, {kind} path, live loop {lanes}-lane vectors ({path})"
        except (EngineError, OSError, AttributeError, subprocess.SubprocessError) as exc:
            lib, status = None, f"TorchScript only: {exc}"
        _STATE["lib"], _STATE["status"] = lib, status
        return lib


def kernel_status() -> str:
    """One line: which path batched plans take, and why (after :func:`load_kernels`)."""
    load_kernels()
    tuned = _MALLOC.get("status")
    return str(_STATE["status"]) + (f"; {tuned}" if tuned else "")


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_MALLOC: dict[str, str] = {}


def keep_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse instead of handing it back to the OS.

    Why: a batched forward allocates and frees MB-sized activations dozens of times; with
    glibc's defaults each comes back from the OS as fresh pages, and their page faults cost
    more than some of the convolutions (measured; docs/history.md). Process-wide and kept for
    the process's life; the resident size stays at its peak. Called when a batched engine is
    built — the live copilot (batch 1) never builds one. Returns whether it took effect (glibc
    only; elsewhere nothing changes).
    """
    with _LOCK:
        if "status" in _MALLOC:
            return _MALLOC["status"].startswith("glibc")
        ok = False
        if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
            try:
                mallopt = ctypes.CDLL(None).mallopt
                mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
                ok = mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1
                ok = mallopt(_M_MMAP_THRESHOLD, 32 << 20) == 1 and ok
            except (OSError, AttributeError):
                ok = False
        _MALLOC["status"] = (
            "glibc keeps freed memory (mallopt)" if ok else "allocator left as it is"
        )
        return ok


def _reset_for_tests() -> None:
    with _LOCK:
        _STATE.clear()
        _MALLOC.clear()


# ------------------------------------------------------------------------------------ engine
@dataclass(frozen=True)
class _Conv:
    weight: torch.Tensor  # (out, in, 1, k), channels-last
    bias: torch.Tensor | None
    stride: tuple[int, int]
    padding: tuple[int, int]
    output_padding: tuple[int, int] | None = None  # set for a transposed convolution

    @classmethod
    def of(cls, m: nn.Module) -> _Conv:
        if not isinstance(m, nn.Conv1d | nn.ConvTranspose1d):
            raise EngineError(f"not a 1-D convolution: {type(m).__name__}")
        if m.groups != 1 or m.dilation != (1,) or isinstance(m.padding, str):
            raise EngineError(f"unsupported convolution arguments in {m}")
        if isinstance(m, nn.Conv1d) and m.padding_mode != "zeros":
            raise EngineError(f"unsupported padding mode in {m}")
        # clone: for a 1x1 kernel the view is already channels-last and would alias the model
        w = m.weight.detach().unsqueeze(2).clone(memory_format=CL)
        b = None if m.bias is None else m.bias.detach().clone()
        out_pad = (0, m.output_padding[0]) if isinstance(m, nn.ConvTranspose1d) else None
        return cls(w, b, (1, m.stride[0]), (0, m.padding[0]), out_pad)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.output_padding is None:
            y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding)
        else:
            y = F.conv_transpose2d(
                x, self.weight, self.bias, self.stride, self.padding, self.output_padding
            )
        return y.contiguous(memory_format=CL)


@dataclass(frozen=True)
class _Norm:
    weight: torch.Tensor
    bias: torch.Tensor
    groups: int
    eps: float

    @classmethod
    def of(cls, m: nn.GroupNorm) -> _Norm:
        if not m.affine:
            raise EngineError("GroupNorm without affine parameters is not supported")
        if m.num_channels > MAX_CHANNELS or m.num_channels % m.num_groups:
            raise EngineError(f"unsupported GroupNorm shape {m}")
        return cls(m.weight.detach().clone(), m.bias.detach().clone(), m.num_groups, m.eps)


@dataclass(frozen=True)
class _ConvNormMish:
    conv: _Conv
    norm: _Norm

    @classmethod
    def of(cls, m: Conv1dBlock) -> _ConvNormMish:
        return cls(_Conv.of(m.conv), _Norm.of(m.norm))


@dataclass(frozen=True)
class _ResBlock:
    block1: _ConvNormMish
    block2: _ConvNormMish
    residual: _Conv | None
    offset: int
    channels: int

    @classmethod
    def of(cls, m: ConditionalResidualBlock1D) -> _ResBlock:
        res = None if isinstance(m.residual, nn.Identity) else _Conv.of(m.residual)
        return cls(
            _ConvNormMish.of(m.block1), _ConvNormMish.of(m.block2), res, m.offset, m.out_channels
        )


class ChannelsLastBody:
    """:class:`UnetBody`'s forward on channels-last activations with the fused kernels.

    A snapshot of the body's weights (like the sampler's frozen body): build a new one after
    the weights change. Call as ``engine(x, film)`` with the body's arguments.
    """

    def __init__(self, body: UnetBody, lib: ctypes.CDLL) -> None:
        self._fn = lib.disco_group_norm_mish
        # constant row encodings fed beside the sample (UnetBody.positions), if any
        self.positions = body.positions.detach().clone() if body.positional_channels else None
        self.down = [
            (_ResBlock.of(a), _ResBlock.of(b), None if isinstance(s, nn.Identity) else _Conv.of(s))
            for a, b, s in body.down
        ]
        self.mid = [_ResBlock.of(b) for b in body.mid]
        self.up = [(_ResBlock.of(a), _ResBlock.of(b), _Conv.of(u)) for a, b, u in body.up]
        final = body.final
        if len(final) != 2 or not isinstance(final[0], Conv1dBlock):
            raise EngineError("unexpected final layers")
        self.final = (_ConvNormMish.of(final[0]), _Conv.of(final[1]))
        blocks = [
            *(b for lv in self.down for b in lv[:2]),
            *self.mid,
            *(b for lv in self.up for b in lv[:2]),
        ]
        self.film_dim = max((b.offset + 2 * b.channels for b in blocks), default=0)

    @classmethod
    def create(cls, body: UnetBody) -> ChannelsLastBody | None:
        """The engine for ``body``, or None when the kernels are unavailable or the network has
        a layer the engine does not run (the reason goes to :func:`kernel_status`)."""
        lib = load_kernels()
        if lib is None:
            return None
        try:
            engine = cls(body, lib)
        except EngineError as exc:
            with _LOCK:
                _STATE["status"] = f"TorchScript only for this network: {exc}"
            return None
        keep_freed_memory()
        return engine

    def _norm_mish(
        self,
        x: torch.Tensor,
        block: _ConvNormMish,
        film: torch.Tensor | None = None,
        offset: int = 0,
        residual: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """In place on the convolution output ``x`` (B, C, 1, L), channels-last."""
        b, c, _, length = x.shape
        n = block.norm
        scale = shift = None
        stride = 0
        if film is not None:
            base = film.data_ptr()
            scale, shift, stride = base + 4 * offset, base + 4 * (offset + c), film.shape[1]
        rc = self._fn(
            x.data_ptr(),
            x.data_ptr(),
            b,
            length,
            c,
            n.groups,
            n.eps,
            n.weight.data_ptr(),
            n.bias.data_ptr(),
            scale,
            shift,
            stride,
            None if residual is None else residual.data_ptr(),
        )
        if rc != 0:
            raise EngineError(f"kernel refused shape (B={b}, C={c}, L={length}, G={n.groups})")
        return x

    def _res(self, blk: _ResBlock, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        h = self._norm_mish(blk.block1.conv(x), blk.block1, film, blk.offset)
        h = blk.block2.conv(h)
        r = x if blk.residual is None else blk.residual(x)
        if r.shape != h.shape:
            raise EngineError(f"residual {tuple(r.shape)} does not match {tuple(h.shape)}")
        return self._norm_mish(h, blk.block2, residual=r.contiguous(memory_format=CL))

    def __call__(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """ε for samples ``x`` (B, P, A) given FiLM parameters ``film`` (B, F, 1)."""
        if x.dtype != torch.float32 or film.dtype != torch.float32:
            raise EngineError("the engine runs float32 only")
        if x.device.type != "cpu" or film.device.type != "cpu":
            raise EngineError("the engine runs on the CPU only")
        film = film.reshape(film.shape[0], -1)
        if film.shape[0] == 1 and x.shape[0] > 1:  # one FiLM for the batch, as the body allows
            film = film.expand(x.shape[0], -1)
        if film.shape != (x.shape[0], self.film_dim):
            raise EngineError(
                f"FiLM must be ({x.shape[0]}, {self.film_dim}[, 1]), got {tuple(film.shape)}"
            )
        film = film.contiguous()
        h = x.transpose(1, 2)
        if self.positions is not None:
            if x.shape[1] != self.positions.shape[1]:
                raise EngineError(
                    f"samples must have {self.positions.shape[1]} rows, got {x.shape[1]}"
                )
            h = torch.cat((h, self.positions.expand(h.shape[0], -1, -1)), dim=1)
        h = h.unsqueeze(2).contiguous(memory_format=CL)
        skips: list[torch.Tensor] = []
        for first, second, sample in self.down:
            h = self._res(second, self._res(first, h, film), film)
            skips.append(h)
            if sample is not None:
                h = sample(h)
        for blk in self.mid:
            h = self._res(blk, h, film)
        for first, second, up in self.up:
            h = torch.cat((h, skips.pop()), dim=1).contiguous(memory_format=CL)
            h = up(self._res(second, self._res(first, h, film), film))
        block, out = self.final
        h = self._norm_mish(block.conv(h), block)
        return out(h).squeeze(2).transpose(1, 2)
