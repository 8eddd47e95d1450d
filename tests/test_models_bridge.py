"""torch <-> JAX bridge: zero copy, dtype preservation, explicit copies with reasons."""

from __future__ import annotations

import warnings

import jax
import numpy as onp
import pytest
from jax import numpy as jnp

torch = pytest.importorskip("torch", reason="torch is the models extra: pip install torch==2.13.0")

from models.bridge import (  # noqa: E402
    BridgeCopyWarning,
    Transfer,
    data_pointer,
    jax_to_torch,
    torch_to_jax,
    tree_torch_to_jax,
)
from models.errors import BridgeError  # noqa: E402

FLOATS = [torch.float32, torch.float64, torch.bfloat16, torch.float16]
INTS = [torch.int32, torch.int64, torch.uint8, torch.bool, torch.int8]


def _values(dtype: torch.dtype) -> torch.Tensor:
    gen = torch.Generator().manual_seed(3)
    if dtype == torch.bool:
        return torch.rand(6, 5, generator=gen) > 0.5
    if dtype.is_floating_point:
        return torch.randn(6, 5, generator=gen, dtype=torch.float64).to(dtype)
    return torch.randint(0, 100, (6, 5), generator=gen).to(dtype)


@pytest.mark.parametrize("dtype", FLOATS + INTS)
def test_torch_to_jax_shares_memory_and_keeps_dtype(dtype):
    t = _values(dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("error", BridgeCopyWarning)
        a, info = torch_to_jax(t, return_info=True)
    assert info == Transfer(False, None)
    assert data_pointer(a) == t.data_ptr()
    assert str(a.dtype) == str(t.dtype).removeprefix("torch.")
    # Same bits: compare through a 64-bit view where numpy lacks the dtype.
    back = torch.from_dlpack(a)
    assert torch.equal(back, t)


@pytest.mark.parametrize("dtype", FLOATS + INTS)
def test_round_trip_jax_torch_jax(dtype):
    t = _values(dtype)
    a = torch_to_jax(t)
    t2, info = jax_to_torch(a, return_info=True)
    assert not info.copied
    assert t2.dtype == t.dtype and t2.data_ptr() == t.data_ptr()
    assert torch.equal(t2, t)
    a2 = torch_to_jax(t2)
    assert a2.dtype == a.dtype
    assert bool(jnp.all(a2 == a))


def test_jax_to_torch_shares_memory():
    a = jnp.arange(24, dtype=jnp.float32).reshape(4, 6) * 0.5
    t = jax_to_torch(a)
    assert t.data_ptr() == data_pointer(a)
    onp.testing.assert_array_equal(t.numpy(), onp.asarray(a))


def test_integer_mask_round_trip_keeps_values():
    masks = torch.zeros(3, 8, 9, dtype=torch.int32)
    masks[1, 2:5, 3:7] = 4
    masks[2, 0, 0] = 2**31 - 1
    a = torch_to_jax(masks)
    assert a.dtype == jnp.int32 and int(a[2, 0, 0]) == 2**31 - 1
    assert torch.equal(jax_to_torch(a), masks)


def test_non_contiguous_is_copied_once_with_reason():
    t = torch.arange(48, dtype=torch.float64).reshape(6, 8)[:, ::2]
    with pytest.warns(BridgeCopyWarning, match="not contiguous"):
        a, info = torch_to_jax(t, return_info=True)
    assert info.copied and "not contiguous" in info.reason
    onp.testing.assert_array_equal(onp.asarray(a), t.numpy())
    with pytest.raises(BridgeError, match="allow_copy=True"):
        torch_to_jax(t, allow_copy=False)


def test_unaligned_view_is_reported_not_hidden():
    base = torch.arange(65, dtype=torch.float32)
    t = base[1:]  # contiguous, 4 bytes past a 64-byte boundary
    assert t.is_contiguous() and t.data_ptr() % 64 != 0
    with pytest.warns(BridgeCopyWarning, match="64-byte"):
        a, info = torch_to_jax(t, return_info=True)
    assert info.copied
    # The claim is checked against the pointers, not assumed.
    assert data_pointer(a) != t.data_ptr()
    onp.testing.assert_array_equal(onp.asarray(a), t.numpy())


def test_requires_grad_is_detached_without_copy():
    t = torch.ones(4, 4, requires_grad=True)
    a, info = torch_to_jax(t, return_info=True)
    assert not info.copied and data_pointer(a) == t.data_ptr()


def test_non_dlpack_inputs_are_converted_with_a_reason():
    sparse = torch.eye(4, dtype=torch.float32).to_sparse()
    with pytest.warns(BridgeCopyWarning, match="not strided"):
        a, info = torch_to_jax(sparse, return_info=True)
    assert info.copied
    onp.testing.assert_array_equal(onp.asarray(a), onp.eye(4, dtype=onp.float32))

    z = torch.tensor([1 + 2j, 3 - 1j], dtype=torch.complex64).conj()
    assert z.is_conj()
    with pytest.warns(BridgeCopyWarning, match="conjugate"):
        a = torch_to_jax(z)
    onp.testing.assert_array_equal(onp.asarray(a), onp.array([1 - 2j, 3 + 1j], onp.complex64))


def test_wrong_types_and_meta_tensors_raise():
    with pytest.raises(BridgeError, match="expected a torch.Tensor"):
        torch_to_jax(onp.zeros(3))
    with pytest.raises(BridgeError, match="meta tensor"):
        torch_to_jax(torch.empty(3, device="meta"))
    with pytest.raises(BridgeError, match="expected a jax.Array"):
        jax_to_torch(onp.zeros(3))


def test_float64_without_x64_raises_instead_of_narrowing():
    t = torch.zeros(3, dtype=torch.float64)
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(BridgeError, match="jax_enable_x64"):
            torch_to_jax(t)
        # float32 still shares memory with x64 off.
        t32 = torch.zeros(16, dtype=torch.float32)
        assert data_pointer(torch_to_jax(t32)) == t32.data_ptr()
    finally:
        jax.config.update("jax_enable_x64", True)


def test_tree_conversion_keeps_non_tensor_leaves():
    tree = {"a": torch.ones(2), "b": [torch.zeros(3, dtype=torch.int32), "label"], "c": None}
    out = tree_torch_to_jax(tree)
    assert out["b"][1] == "label" and out["c"] is None
    assert out["b"][0].dtype == jnp.int32
    assert data_pointer(out["a"]) == tree["a"].data_ptr()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_zero_copy_or_explicit_copy():
    t = torch.arange(64, dtype=torch.float32, device="cuda")
    a, info = torch_to_jax(t, return_info=True)
    has_gpu = any(d.platform == "gpu" for d in jax.devices())
    if has_gpu:
        assert not info.copied and data_pointer(a) == t.data_ptr()
        back = jax_to_torch(a)
        assert back.device.type == "cuda" and back.data_ptr() == t.data_ptr()
    else:
        assert info.copied and "CUDA backend" in info.reason
    onp.testing.assert_array_equal(onp.asarray(a), t.cpu().numpy())


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32, torch.int32])
def test_host_copy_fallback_when_dlpack_fails(monkeypatch, dtype):
    t = _values(dtype)

    def refuse(*args, **kwargs):
        raise BufferError("no DLPack today")

    monkeypatch.setattr(jax.dlpack, "from_dlpack", refuse)
    with pytest.warns(BridgeCopyWarning, match="DLPack export failed"):
        a, info = torch_to_jax(t, return_info=True)
    assert info.copied and str(a.dtype) == str(t.dtype).removeprefix("torch.")
    monkeypatch.setattr(torch, "from_dlpack", refuse)
    with pytest.warns(BridgeCopyWarning, match="host copy"):
        back = jax_to_torch(a)
    assert back.dtype == t.dtype and torch.equal(back, t)
    with pytest.raises(BridgeError, match="cannot be shared without a copy"):
        jax_to_torch(a, allow_copy=False)
