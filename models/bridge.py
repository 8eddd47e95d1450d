"""torch <-> JAX through DLPack, without copying where the memory allows it.

:func:`torch_to_jax` and :func:`jax_to_torch` hand the same buffer from one library
to the other (CPU and CUDA). Where that is impossible they make exactly one explicit
copy and say why: a :class:`BridgeCopyWarning` is emitted and, with
``return_info=True``, a :class:`Transfer` record comes back beside the array.
Whether memory is shared is never assumed: it is read off the two data pointers.

Reasons for a copy
------------------
- the tensor is not contiguous (``tensor.contiguous()``);
- its layout is not strided (sparse), it is quantized, or it carries a lazy
  conjugate / negative bit;
- the two libraries do not share a device (a CUDA tensor while JAX runs on the CPU
  only, an MPS tensor);
- DLPack export fails for another reason (then a host copy through numpy);
- JAX itself copied the buffer (it needs 64-byte-aligned CPU buffers; an offset
  view such as ``tensor[1:]`` is usually not aligned).

Never done silently
-------------------
Narrowing: a 64-bit tensor while ``jax_enable_x64`` is off would become 32-bit in
JAX; that raises :class:`~models.errors.BridgeError` instead. Unsupported dtypes
and meta tensors (no data) raise too.

Aliasing
--------
A zero-copy JAX array shares memory with the tensor: do not modify the tensor in
place while the array is in use (JAX assumes its arrays never change). The DLPack
capsule keeps the torch storage alive as long as the JAX array lives.

torch is imported lazily, so importing this module does not need torch.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Tuple

import jax
import numpy as onp
from jax import numpy as jnp

from models.errors import BridgeError, MissingPackageError

__all__ = [
    "BridgeCopyWarning",
    "Transfer",
    "import_torch",
    "torch_to_jax",
    "jax_to_torch",
    "tree_torch_to_jax",
    "data_pointer",
]

_X64_ONLY = ("float64", "int64", "uint64", "complex128")
_SUPPORTED = (
    "float16",
    "bfloat16",
    "float32",
    "float64",
    "complex64",
    "complex128",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "uint64",
    "bool",
)


class BridgeCopyWarning(UserWarning):
    """A torch <-> JAX transfer had to copy; the message gives the reason."""


@dataclass(frozen=True)
class Transfer:
    """What a transfer did.

    Attributes
    ----------
    copied:
        True where the result does not share memory with the input.
    reason:
        Why it was copied (``None`` when it was not).
    """

    copied: bool
    reason: str | None = None


def import_torch() -> Any:
    """Import torch, or raise a one-line error saying how to install it."""
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - torch is in the models extra
        raise MissingPackageError(
            "torch is not installed: run `pip install torch==2.13.0` "
            '(or `pip install -e ".[models]"`)'
        ) from exc
    return torch


def data_pointer(array: jax.Array) -> int:
    """Address of the first element of a single-device JAX array."""
    return array.addressable_data(0).unsafe_buffer_pointer()


def _dtype_name(tensor: Any) -> str:
    return str(tensor.dtype).removeprefix("torch.")


def _copy_note(name: str, reasons: list[str], allow_copy: bool) -> None:
    if not allow_copy:
        raise BridgeError(
            f"{name}: cannot be shared without a copy ({'; '.join(reasons)}); "
            "pass allow_copy=True or make the tensor contiguous on a shared device"
        )


def _finish(
    out: Any, reasons: list[str], return_info: bool, name: str
) -> Any | Tuple[Any, Transfer]:
    info = Transfer(bool(reasons), "; ".join(reasons) if reasons else None)
    if info.copied:
        warnings.warn(f"{name}: copied ({info.reason})", BridgeCopyWarning, stacklevel=3)
    return (out, info) if return_info else out


def _jax_has_gpu() -> bool:
    try:
        return len(jax.devices("gpu")) > 0
    except RuntimeError:
        return False


def _host_copy_to_jax(tensor: Any) -> jax.Array:
    """One host copy through numpy (bfloat16 travels as its 16-bit pattern)."""
    torch = import_torch()
    t = tensor.detach().cpu()
    if t.dtype == torch.bfloat16:
        bits = jnp.asarray(t.view(torch.int16).numpy().copy())
        return jax.lax.bitcast_convert_type(bits, jnp.bfloat16)
    return jnp.asarray(t.numpy().copy())


def torch_to_jax(
    tensor: Any,
    *,
    allow_copy: bool = True,
    return_info: bool = False,
    name: str = "tensor",
) -> jax.Array | Tuple[jax.Array, Transfer]:
    """A torch tensor as a JAX array, sharing its memory where possible.

    Parameters
    ----------
    tensor:
        A ``torch.Tensor`` on the CPU or a CUDA device. A tensor that requires
        grad is detached first (no copy).
    allow_copy:
        If False, raise :class:`~models.errors.BridgeError` instead of copying.
    return_info:
        Also return a :class:`Transfer` saying whether, and why, it was copied.
    name:
        How to name the input in messages.

    Returns
    -------
    The JAX array (on the matching JAX device), and the :class:`Transfer` when
    ``return_info`` is True.
    """
    torch = import_torch()
    if not isinstance(tensor, torch.Tensor):
        raise BridgeError(f"{name}: expected a torch.Tensor, got {type(tensor).__name__}")
    t = tensor.detach()
    reasons: list[str] = []

    if t.device.type == "meta":
        raise BridgeError(f"{name}: a meta tensor holds no data; materialise it first")
    if t.layout != torch.strided:
        reasons.append(f"layout {t.layout} is not strided")
        _copy_note(name, reasons, allow_copy)
        t = t.to_dense()
    if t.is_quantized:
        reasons.append("quantized tensors have no DLPack form (dequantized)")
        _copy_note(name, reasons, allow_copy)
        t = t.dequantize()
    if t.is_conj():
        reasons.append("lazy conjugate bit resolved")
        _copy_note(name, reasons, allow_copy)
        t = t.resolve_conj()
    if t.is_neg():
        reasons.append("lazy negative bit resolved")
        _copy_note(name, reasons, allow_copy)
        t = t.resolve_neg()

    dtype = _dtype_name(t)
    if dtype not in _SUPPORTED:
        raise BridgeError(
            f"{name}: dtype {dtype} has no JAX counterpart here; cast it (e.g. .float())"
        )
    if dtype in _X64_ONLY and not jax.config.jax_enable_x64:
        raise BridgeError(
            f"{name}: {dtype} would be narrowed to 32 bits because jax_enable_x64 is off; "
            "call jax.config.update('jax_enable_x64', True) or cast the tensor first"
        )

    if t.device.type == "cuda":
        if not _jax_has_gpu():
            reasons.append("JAX has no CUDA backend (install jax[cuda12]); moved to the CPU")
            _copy_note(name, reasons, allow_copy)
            t = t.cpu()
    elif t.device.type != "cpu":
        reasons.append(f"JAX cannot read {t.device.type} memory; moved to the CPU")
        _copy_note(name, reasons, allow_copy)
        t = t.cpu()

    if not t.is_contiguous():
        reasons.append(f"not contiguous (shape {tuple(t.shape)}, strides {t.stride()})")
        _copy_note(name, reasons, allow_copy)
        t = t.contiguous()

    try:
        out = jax.dlpack.from_dlpack(t)
    except (BufferError, RuntimeError, TypeError, ValueError) as exc:
        reasons.append(f"DLPack export failed ({type(exc).__name__}: {exc}); host copy")
        _copy_note(name, reasons, allow_copy)
        out = _host_copy_to_jax(t)
        return _finish(out, reasons, return_info, name)

    if t.numel() > 0 and not reasons and data_pointer(out) != t.data_ptr():
        aligned = t.data_ptr() % 64 == 0
        why = "JAX copied the buffer" + ("" if aligned else " (data not 64-byte aligned)")
        reasons.append(why)
        _copy_note(name, reasons, allow_copy)
    return _finish(out, reasons, return_info, name)


def _host_copy_to_torch(array: jax.Array) -> Any:
    torch = import_torch()
    host = onp.asarray(array)
    if array.dtype == jnp.bfloat16:
        return torch.from_numpy(host.view(onp.int16).copy()).view(torch.bfloat16)
    return torch.from_numpy(onp.array(host, copy=True))


def jax_to_torch(
    array: jax.Array,
    *,
    allow_copy: bool = True,
    return_info: bool = False,
    name: str = "array",
) -> Any | Tuple[Any, Transfer]:
    """A JAX array as a torch tensor, sharing its memory where possible.

    The tensor lives on the array's device (``cpu`` or ``cuda:i``). An array
    sharded over several devices is gathered to the host (one copy). Parameters
    as in :func:`torch_to_jax`.
    """
    torch = import_torch()
    if not isinstance(array, jax.Array):
        raise BridgeError(f"{name}: expected a jax.Array, got {type(array).__name__}")
    reasons: list[str] = []
    if array.is_deleted():
        raise BridgeError(f"{name}: the JAX array has been deleted (donated); pass a live array")
    if len(array.devices()) > 1:
        reasons.append(f"sharded over {len(array.devices())} devices; gathered to the host")
        _copy_note(name, reasons, allow_copy)
        return _finish(_host_copy_to_torch(array), reasons, return_info, name)
    try:
        out = torch.from_dlpack(array)
    except (BufferError, RuntimeError, TypeError, ValueError) as exc:
        reasons.append(f"DLPack export failed ({type(exc).__name__}: {exc}); host copy")
        _copy_note(name, reasons, allow_copy)
        return _finish(_host_copy_to_torch(array), reasons, return_info, name)
    if array.size > 0 and out.data_ptr() != data_pointer(array):
        reasons.append("torch copied the buffer")
        _copy_note(name, reasons, allow_copy)
    return _finish(out, reasons, return_info, name)


def tree_torch_to_jax(tree: Any, *, allow_copy: bool = True) -> Any:
    """Apply :func:`torch_to_jax` to every tensor leaf of a dict / list / tuple tree.

    Leaves that are not tensors (strings, numbers, None) are returned unchanged.
    """
    torch = import_torch()

    def convert(path: str, x: Any) -> Any:
        if isinstance(x, torch.Tensor):
            return torch_to_jax(x, allow_copy=allow_copy, name=path)
        if isinstance(x, dict):
            return {k: convert(f"{path}.{k}", v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return type(x)(convert(f"{path}[{i}]", v) for i, v in enumerate(x))
        return x

    return convert("outputs", tree)
