"""Glue between Warp element kernels and PyTorch autograd.

A force term is a Warp kernel that reads per-element inputs (positions, rest data, material
tables) and writes per-element outputs (forces) or adds them into shared ones (its matrix blocks
into the blocks of the implicit matrix: ``block_targets``). ``element_kernel_apply`` runs it
as a ``torch.autograd.Function``: the forward launches the kernel, the backward launches Warp's
adjoint of the same kernel, so every output (forces *and* matrix blocks) is differentiated
exactly with respect to every floating-point input. The adjoint is Warp's generated one, except
for functions that register their own with ``wp.func_grad`` (the stretching and bending blocks:
the generated adjoint of their unrolled block loops costs 4–9× their forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
import weakref
from typing import Any, Sequence


import torch
import warp as wp

from clothgrad._warp_runtime import init_warp
from clothgrad.validation import check_index_range

wp.config.log_level = wp.LOG_WARNING
init_warp()


@dataclass(frozen=True)
class WarpTypes:
    """The Warp types of one floating-point precision."""

    scalar: Any
    vec2: Any
    vec3: Any
    vec4: Any
    mat22: Any
    mat33: Any


@lru_cache(maxsize=None)
def warp_types(dtype: torch.dtype) -> WarpTypes:
    """Warp scalar/vector/matrix types matching a torch floating dtype (float32 or float64)."""
    scalar = {torch.float64: wp.float64, torch.float32: wp.float32}.get(dtype)
    if scalar is None:
        raise TypeError(f"clothgrad kernels support float32 and float64, not {dtype}")
    return WarpTypes(
        scalar=scalar,
        vec2=wp.types.vector(2, scalar),
        vec3=wp.types.vector(3, scalar),
        vec4=wp.types.vector(4, scalar),
        mat22=wp.types.matrix((2, 2), scalar),
        mat33=wp.types.matrix((3, 3), scalar),
    )


@dataclass(frozen=True)
class Arg:
    """How one torch tensor is passed to a kernel.

    Attributes:
        warp_dtype: The Warp element type (e.g. a vec3 type); the tensor's trailing dimensions
            are consumed by it.
        ndim: Number of array dimensions seen by the kernel.
        summed: For an output: the kernel adds into it (``wp.atomic_add``), so it starts at zero.
    """

    warp_dtype: Any
    ndim: int = 1
    summed: bool = False


@dataclass(frozen=True)
class ElementKernel:
    """A Warp kernel with the layout of its tensor inputs and outputs.

    Attributes:
        kernel: The Warp kernel; its parameters are the inputs, then the outputs, in order.
        inputs: Layout of each input (``None`` for a Python scalar passed by value).
        outputs: Layout of each output.
    """

    kernel: Any
    inputs: tuple[Arg | None, ...]
    outputs: tuple[Arg, ...]


def _to_warp(tensor: torch.Tensor, arg: Arg) -> Any:
    # a bare array descriptor (it keeps the tensor alive): a third of the cost of a wp.array
    return wp.from_torch(tensor.detach().contiguous(), dtype=arg.warp_dtype, return_ctype=True)


# Wrapping a tensor costs a few µs, and there are a dozen per launch. Inputs that do not require
# grad (the model's rest data, index arrays) are wrapped once and reused while the tensor lives
# and is not modified in place (its version counter is unchanged).
_INPUT_ARRAYS: dict[int, tuple[Any, int, Any, Any]] = {}


def _input_to_warp(tensor: torch.Tensor, arg: Arg) -> Any:
    if tensor.requires_grad:
        return _to_warp(tensor, arg)
    key = id(tensor)
    cached = _INPUT_ARRAYS.get(key)
    if cached is not None and cached[0]() is tensor and cached[1] == tensor._version and cached[2] is arg.warp_dtype:
        return cached[3]
    array = _to_warp(tensor, arg)
    alive = weakref.ref(tensor, lambda _, key=key: _INPUT_ARRAYS.pop(key, None))
    _INPUT_ARRAYS[key] = (alive, tensor._version, arg.warp_dtype, array)
    return array


def _launch(spec: ElementKernel, dim: int, inputs: Sequence[Any], outputs: Sequence[torch.Tensor], **adjoint: Any) -> None:
    device = wp.device_from_torch(outputs[0].device)
    wp_inputs = [x if a is None else _input_to_warp(x, a) for x, a in zip(inputs, spec.inputs)]
    wp_outputs = [_to_warp(y, a) for y, a in zip(outputs, spec.outputs)]
    if adjoint:
        adj_in = [
            (0 if a is None else None) if g is None else _to_warp(g, a)
            for g, a in zip(adjoint["adj_inputs"], spec.inputs)
        ]
        adj_out = [_to_warp(g, a) for g, a in zip(adjoint["adj_outputs"], spec.outputs)]
        wp.launch(
            spec.kernel, dim=dim, inputs=wp_inputs, outputs=wp_outputs, adj_inputs=adj_in,
            adj_outputs=adj_out, adjoint=True, device=device,
        )
    else:
        wp.launch(spec.kernel, dim=dim, inputs=wp_inputs, outputs=wp_outputs, device=device)


class _ElementKernelFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, spec, dim, output_shapes, *inputs):  # type: ignore[override]
        ref = next(x for x in inputs if isinstance(x, torch.Tensor) and x.is_floating_point())
        outputs = [
            (torch.zeros if arg.summed else torch.empty)(shape, dtype=ref.dtype, device=ref.device)
            for shape, arg in zip(output_shapes, spec.outputs)
        ]
        _launch(spec, dim, inputs, outputs)
        ctx.spec, ctx.dim, ctx.output_shapes = spec, dim, output_shapes
        ctx.scalars = [None if isinstance(x, torch.Tensor) else x for x in inputs]
        ctx.save_for_backward(*[x for x in inputs if isinstance(x, torch.Tensor)])
        return tuple(outputs)

    # The adjoint of an element kernel is Warp's reverse-mode replay of the same kernel: given
    # ∂L/∂(outputs) it accumulates ∂L/∂(inputs) = Σ (∂outputs/∂inputs)ᵀ ∂L/∂(outputs), exactly
    # (no approximation of the matrix blocks: their own dependence on x and on the tables is
    # differentiated too).
    @staticmethod
    def backward(ctx, *grad_outputs):  # type: ignore[override]
        saved = iter(ctx.saved_tensors)
        inputs = [next(saved) if s is None else s for s in ctx.scalars]
        adj_inputs = [
            torch.zeros_like(x) if isinstance(x, torch.Tensor) and x.is_floating_point() and need else None
            for x, need in zip(inputs, ctx.needs_input_grad[3:])
        ]
        ref = next(x for x in inputs if isinstance(x, torch.Tensor) and x.is_floating_point())
        adj_outputs = [
            torch.zeros(s, dtype=ref.dtype, device=ref.device) if g is None else g.contiguous()
            for g, s in zip(grad_outputs, ctx.output_shapes)
        ]
        # the adjoint launch replays the forward into outputs nobody reads
        scratch = [torch.empty(s, dtype=ref.dtype, device=ref.device) for s in ctx.output_shapes]
        _launch(ctx.spec, ctx.dim, inputs, scratch, adj_inputs=adj_inputs, adj_outputs=adj_outputs)
        return (None, None, None, *adj_inputs)


def block_targets(target: torch.Tensor | None, count: int | None, slots: int, device: torch.device) -> tuple[torch.Tensor, int]:
    """Where an element kernel adds each of its ``slots`` matrix blocks: a block of ``count``.

    Adding into the pattern's blocks inside the kernel replaces a scatter-sum of per-element
    blocks (at 64² the 195k hinge blocks alone were 4 ms a step forward and 3 ms backward). On the
    CPU a kernel's elements run in order, so each block is summed in element order, bit for bit
    as a scatter-sum sorted by element; on CUDA the order of the atomic adds is not fixed.

    Args:
        target: Block index of each slot, int [slots] in [0, count); ``None``: every slot its own
            block (the per-element blocks).
        count: Number of blocks (with ``target``).

    Returns:
        ``(target int32 [slots], count)``.
    """
    if target is None:
        return torch.arange(slots, dtype=torch.int32, device=device), slots
    if count is None:
        raise ValueError("block_targets needs the block count with a target")
    if target.shape != (slots,):
        raise ValueError(f"block target must have shape ({slots},), got {tuple(target.shape)}")
    check_index_range("block target", target, count)
    return target.to(device=device, dtype=torch.int32).contiguous(), count


def element_kernel_apply(
    spec: ElementKernel, dim: int, output_shapes: Sequence[tuple[int, ...]], *inputs: Any
) -> tuple[torch.Tensor, ...]:
    """Launch ``spec.kernel`` over ``dim`` elements as a differentiable torch operation.

    Args:
        spec: The kernel and its argument layout.
        dim: Number of threads (elements).
        output_shapes: Torch shapes of the outputs (trailing dims match the Warp types).
        *inputs: Torch tensors (or Python scalars where the layout says ``None``).

    Returns:
        The output tensors.
    """
    return _ElementKernelFunction.apply(spec, dim, tuple(map(tuple, output_shapes)), *inputs)
