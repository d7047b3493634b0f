"""The reverse loop of a live (batch-1) plan as one C call: :class:`FusedReverseLoop`.

Why: a live plan runs one episode through 30–100 network forwards of a few MFLOP each. At that
size a forward is mostly per-operation overhead — in both the frozen TorchScript loop and the
channels-last engine the convolutions' arithmetic was a fraction of a forward's measured time
(docs/history.md, "Inference speed") — and the engine, stepped from Python, holds the
interpreter lock between its operations, the lock the study's control loop needs every frame.
:file:`loop.c` runs the whole plan (every forward, the DDPM steps and the RePaint inpainting
between them) over a flat list of operations built here once per weight set, with hand-tiled
convolutions on activations that stay in L1; ctypes releases the interpreter lock for the
whole call, so the control thread never waits on a plan.

It runs on one thread (the other core stays with the control loop and the simulation) and is
exact to float32 rounding: the same functions as :class:`~policies.diffusion.modeling.UnetBody`
and :class:`~policies.sampler.ReverseLoop` (tested equal to both, and through the sampler to
diffusers' ``DDPMScheduler``, on several network shapes and every prediction type). It is built
into the same cached library as the fused kernels (:mod:`policies.diffusion.engine`): without a
C compiler, or with ``DISCO_FUSED_KERNELS=0``, :meth:`FusedReverseLoop.create` returns None and
the sampler keeps TorchScript.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from policies.diffusion.engine import MAX_CHANNELS, EngineError, load_kernels
from policies.diffusion.modeling import ConditionalResidualBlock1D, Conv1dBlock, UnetBody

# operation codes and record fields: the enums at the top of loop.c
OP_INPUT, OP_CONV, OP_CONVT, OP_NORM, OP_CAT = 1, 2, 3, 4, 5
FIELDS = (
    "op src src2 dst l_in l_out c_in c_in2 c_out k stride pad w b groups film gamma beta eps res"
).split()
_ERRORS = {
    -1: "unknown operation",
    -2: "workspace allocation failed",
    -3: "norm kernel refused a shape",
}


class _Builder:
    """Lays the body out as operations, slots (activation buffers) and one weight blob."""

    def __init__(self) -> None:
        self.ops: list[dict[str, int]] = []
        self.slots: list[tuple[int, int]] = []  # (rows, channels)
        self.blob: list[np.ndarray] = []
        self.size = 0
        self.pad_rows = 1

    def weights(self, t: torch.Tensor | np.ndarray | float) -> int:
        a = np.ascontiguousarray(np.asarray(t, dtype=np.float32).reshape(-1))
        at = self.size
        self.blob.append(a)
        self.size += a.size
        return at

    def slot(self, rows: int, channels: int) -> int:
        self.slots.append((rows, channels))
        return len(self.slots) - 1

    def op(self, code: int, dst: int, **fields: int) -> int:
        rec = dict.fromkeys(FIELDS, -1)
        rec.update(op=code, dst=dst, **fields)
        self.ops.append(rec)
        return dst

    def conv(self, m: nn.Module, src: int) -> int:
        if not isinstance(m, nn.Conv1d | nn.ConvTranspose1d):
            raise EngineError(f"not a 1-D convolution: {type(m).__name__}")
        if m.groups != 1 or m.dilation != (1,) or isinstance(m.padding, str) or m.bias is None:
            raise EngineError(f"unsupported convolution arguments in {m}")
        rows, cin = self.slots[src]
        if cin != m.in_channels:
            raise EngineError(f"{m} gets {cin} channels")
        k, stride, pad = m.kernel_size[0], m.stride[0], m.padding[0]
        w = m.weight.detach()
        if isinstance(m, nn.ConvTranspose1d):
            out_rows = (rows - 1) * stride - 2 * pad + k + m.output_padding[0]
            code, w = OP_CONVT, w.permute(2, 0, 1)  # (in, out, k) -> [k][in][out]
        else:
            if m.padding_mode != "zeros":
                raise EngineError(f"unsupported padding mode in {m}")
            out_rows = (rows + 2 * pad - k) // stride + 1
            code, w = OP_CONV, w.permute(2, 1, 0)  # (out, in, k) -> [k][in][out]
            # rows read outside 0 … rows-1 come from the slot's zero padding
            self.pad_rows = max(self.pad_rows, pad, (out_rows - 1) * stride + k - pad - rows)
        if out_rows < 1:
            raise EngineError(f"{m} leaves no rows of {rows}")
        return self.op(
            code,
            self.slot(out_rows, m.out_channels),
            src=src,
            l_in=rows,
            l_out=out_rows,
            c_in=cin,
            c_out=m.out_channels,
            k=k,
            stride=stride,
            pad=pad,
            w=self.weights(w),
            b=self.weights(m.bias.detach()),
        )

    def norm_mish(self, m: nn.GroupNorm, dst: int, film: int = -1, res: int = -1) -> int:
        rows, c = self.slots[dst]
        if not m.affine or m.num_channels != c or c % m.num_groups or c > MAX_CHANNELS:
            raise EngineError(f"unsupported GroupNorm {m} on {c} channels")
        if res >= 0 and self.slots[res] != (rows, c):
            raise EngineError(f"residual {self.slots[res]} does not match {(rows, c)}")
        return self.op(
            OP_NORM,
            dst,
            l_out=rows,
            c_out=c,
            groups=m.num_groups,
            film=film,
            gamma=self.weights(m.weight.detach()),
            beta=self.weights(m.bias.detach()),
            eps=self.weights(m.eps),
            res=res,
        )

    def block(self, m: Conv1dBlock, src: int, film: int = -1, res: int = -1) -> int:
        return self.norm_mish(m.norm, self.conv(m.conv, src), film, res)

    def res_block(self, m: ConditionalResidualBlock1D, src: int) -> int:
        h = self.block(m.block1, src, film=m.offset)
        r = src if isinstance(m.residual, nn.Identity) else self.conv(m.residual, src)
        return self.block(m.block2, h, res=r)

    def cat(self, a: int, b: int) -> int:
        (rows, c1), (rows2, c2) = self.slots[a], self.slots[b]
        if rows != rows2:
            raise EngineError(f"cannot join {rows} rows with {rows2}")
        dst = self.slot(rows, c1 + c2)
        return self.op(OP_CAT, dst, src=a, src2=b, l_out=rows, c_in=c1, c_in2=c2)


class FusedReverseLoop:
    """:class:`~policies.sampler.ReverseLoop` for one episode, in one C call.

    A snapshot of the body's weights: build a new one after they change. Call it with
    ``ReverseLoop.forward``'s arguments (batch 1); :meth:`forward` is one network forward.
    """

    def __init__(self, body: UnetBody, horizon: int, action_dim: int, lib: ctypes.CDLL) -> None:
        if lib.disco_op_fields() != len(FIELDS):
            raise EngineError("loop.c and loop.py disagree on the operation record")
        self._lib = lib
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        for t in (*body.parameters(), *body.buffers()):
            if t.dtype != torch.float32 or t.device.type != "cpu":
                raise EngineError(
                    f"the fused loop runs float32 CPU networks, not {t.dtype} {t.device}"
                )
        b = _Builder()
        pc = body.positional_channels
        if pc and tuple(body.positions.shape) != (pc, self.horizon):
            raise EngineError(f"row encodings {tuple(body.positions.shape)} for P = {self.horizon}")
        h = b.slot(self.horizon, self.action_dim + pc)
        pos = b.weights(body.positions.detach().T) if pc else -1  # (P, pc) rows
        b.op(OP_INPUT, h, l_out=self.horizon, c_in=self.action_dim, c_in2=pc, w=pos)
        skips = []
        for first, second, sample in body.down:
            h = b.res_block(second, b.res_block(first, h))
            skips.append(h)
            if not isinstance(sample, nn.Identity):
                h = b.conv(sample, h)
        for blk in body.mid:
            h = b.res_block(blk, h)
        for first, second, up in body.up:
            h = b.cat(h, skips.pop())
            h = b.conv(up, b.res_block(second, b.res_block(first, h)))
        final = body.final
        if len(final) != 2 or not isinstance(final[0], Conv1dBlock):
            raise EngineError("unexpected final layers")
        h = b.conv(final[1], b.block(final[0], h))
        if b.slots[h] != (self.horizon, self.action_dim):
            raise EngineError(f"the body ends in {b.slots[h]}, not {(self.horizon, action_dim)}")
        self.film_dim = max(
            (
                m.offset + 2 * m.out_channels
                for m in body.modules()
                if isinstance(m, ConditionalResidualBlock1D)
            ),
            default=0,
        )
        # slot offsets: each slot's rows sit between pad_rows zero rows; slots start 16 floats
        # apart
        offsets, at = [], 0
        for rows, c in b.slots:
            at += b.pad_rows * c
            offsets.append(at)
            at += (rows + b.pad_rows) * c
            at = -(-at // 16) * 16
        self._ops = torch.tensor([[rec[f] for f in FIELDS] for rec in b.ops], dtype=torch.int64)
        self._slots = torch.tensor(offsets, dtype=torch.int64)
        self._ws = at
        self._blob = torch.from_numpy(np.concatenate(b.blob) if b.blob else np.zeros(1, "f4"))

    @classmethod
    def create(cls, body: UnetBody, horizon: int, action_dim: int) -> FusedReverseLoop | None:
        """The fused loop for ``body``, or None when the kernels are unavailable or the network
        has a layer it does not run."""
        lib = load_kernels()
        if lib is None:
            return None
        try:
            return cls(body, horizon, action_dim, lib)
        except EngineError:
            return None

    def _net(self) -> tuple[int, int, int, int, int, int, int]:
        return (
            self._ops.data_ptr(),
            self._ops.shape[0],
            self._slots.data_ptr(),
            self._ws,
            self._blob.data_ptr(),
            self.horizon,
            self.action_dim,
        )

    def _check_sample(self, x: torch.Tensor) -> None:
        if x.shape != (1, self.horizon, self.action_dim) or x.dtype != torch.float32:
            raise EngineError(
                f"the fused loop takes a float32 (1, {self.horizon}, {self.action_dim}) sample, "
                f"got {x.dtype} {tuple(x.shape)}"
            )

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """One network output for ``x`` (1, P, A) given FiLM ``film`` (1, F[, 1])."""
        self._check_sample(x)
        x = x.contiguous()
        film = film.reshape(-1).contiguous()
        if film.numel() != self.film_dim:
            raise EngineError(f"FiLM must hold {self.film_dim} values, got {film.numel()}")
        out = torch.empty_like(x)
        rc = self._lib.disco_unet_forward(
            *self._net(), x.data_ptr(), film.data_ptr(), out.data_ptr()
        )
        if rc:
            raise EngineError(f"fused forward failed: {_ERRORS.get(rc, rc)}")
        return out

    def __call__(self, *args: Any) -> torch.Tensor:
        """The plan for :meth:`prepare`'s arguments (``ReverseLoop.forward``'s): ``x``
        (1, P, A) denoised through ``len(s1)`` levels, as a new tensor."""
        return self.run(self.prepare(*args))

    def prepare(
        self,
        x: torch.Tensor,
        films: torch.Tensor,
        s1: list[float],
        s2: list[float],
        c0: list[float],
        c1: list[float],
        std: list[float],
        step_noise: torch.Tensor,
        known: torch.Tensor,
        ip_a: list[float],
        ip_s: list[float],
        ip_noise: torch.Tensor,
        k_ip: int,
        clip_range: float,
        prediction: list[int],
    ) -> PreparedPlan:
        """Check and lay out one plan's arguments for :meth:`run` (no plan is computed).

        Everything the C loop reads is checked here — shapes, lengths, float32 on the CPU — so a
        bad argument is an :class:`EngineError`, never a read out of bounds.
        """
        self._check_sample(x)
        n = len(s1)
        P, A = self.horizon, self.action_dim
        tensors = {"films": films, "step noise": step_noise, "known": known, "ip": ip_noise}
        for name, t in tensors.items():
            if t.dtype != torch.float32 or t.device.type != "cpu":
                raise EngineError(f"{name} must be float32 on the CPU, got {t.dtype} {t.device}")
        per_step = (s1, s2, c0, c1, std, ip_a, ip_s, prediction)
        if n < 1 or any(len(v) != n for v in per_step):
            raise EngineError(f"need {n} ≥ 1 values per step for every coefficient")
        if not set(prediction) <= {0, 1, 2}:
            raise EngineError(f"need one output kind (0, 1 or 2) per step, got {prediction}")
        if films.numel() != n * self.film_dim:
            raise EngineError(f"FiLM must hold {n} x {self.film_dim} values")
        if n > 1 and (
            step_noise.dim() != 4
            or step_noise.shape[0] < n - 1
            or tuple(step_noise.shape[1:]) != (1, P, A)
        ):
            raise EngineError(f"step noise must be (≥ {n - 1}, 1, {P}, {A})")
        n_known = known.shape[1] if known.dim() == 3 else -1
        if known.shape != (1, n_known, A) or n_known > P:
            raise EngineError(f"known rows must be (1, ≤ {P}, {A})")
        n_ip = min(k_ip, n - 1)
        if (
            n_known
            and n_ip > 0
            and (
                ip_noise.dim() != 4
                or ip_noise.shape[0] < n_ip
                or ip_noise.shape[1] != 1
                or ip_noise.shape[2] < n_known
                or ip_noise.shape[3] != A
            )
        ):
            raise EngineError("inpainting noise does not cover the inpainting steps")
        keep = (
            x.clone(memory_format=torch.contiguous_format),
            films.contiguous(),
            torch.tensor(list(zip(s1, s2, c0, c1, std, strict=True)), dtype=torch.float32),
            torch.tensor(prediction, dtype=torch.int64),
            step_noise.contiguous(),
            known.contiguous(),
            torch.tensor(list(zip(ip_a, ip_s, strict=True)), dtype=torch.float32),
            ip_noise.contiguous(),
        )
        out, films, coef, kinds, step_noise, known, ip, ip_noise = keep
        keep += (self._ops, self._slots, self._blob)  # the network, should this loop be dropped
        argv = (
            *self._net(),
            self.film_dim,
            out.data_ptr(),
            films.data_ptr(),
            n,
            coef.data_ptr(),
            kinds.data_ptr(),
            step_noise.data_ptr(),
            known.data_ptr(),
            n_known,
            k_ip,
            ip.data_ptr(),
            ip_noise.data_ptr(),
            ip_noise.shape[2] if ip_noise.dim() == 4 else 0,
            float(clip_range),
        )
        return PreparedPlan(out, keep, argv)

    def run(self, plan: PreparedPlan) -> torch.Tensor:
        """Compute a prepared plan: one foreign call, during which the interpreter lock is free
        (ctypes releases it). Returns ``plan.out``, written in place."""
        rc = self._lib.disco_reverse_loop(*plan.argv)
        if rc:
            raise EngineError(f"fused reverse loop failed: {_ERRORS.get(rc, rc)}")
        return plan.out


@dataclass(frozen=True)
class PreparedPlan:
    """One plan's arguments laid out for the C call, and the tensors they point into."""

    out: torch.Tensor  # the sample, denoised in place by FusedReverseLoop.run
    tensors: tuple[torch.Tensor, ...]  # kept alive while argv points into them
    argv: tuple[int | float, ...]
