"""The native dense kernel (ematch_jax/kernels/native/dense.cc): x @ w and x @ w.T against float64 products."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import need_native_kernels

from ematch_jax.kernels import native
from ematch_jax.kernels.conv import dense_native

DENSE_TARGET = "ematch_jax_dense_f32"


@pytest.mark.quick
@pytest.mark.parametrize("n,ci,co", [
    (1, 1, 1),
    (7, 5, 3),          # less than a tile everywhere
    (97, 33, 70),       # row tasks of 48 and a partial one, a partial 64-column panel
    (50, 128, 300),     # more output columns than a 256-column block
    (13, 1024, 128),    # the FFN's second layer
])
@pytest.mark.parametrize("transpose", [False, True])
def test_dense_equals_float64_product(n, ci, co, transpose):
    isa = need_native_kernels()
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, ci)).astype(np.float32)
    w = (rng.normal(size=(ci, co)) / np.sqrt(ci)).astype(np.float32)
    run = jax.jit(lambda x, w: dense_native(x, w, transpose=transpose, isa=isa))
    wt = np.ascontiguousarray(w.T) if transpose else w
    out = run(x, wt)
    chex.assert_shape(out, (n, co))
    chex.assert_type(out, jnp.float32)
    np.testing.assert_allclose(out, x.astype(np.float64) @ w.astype(np.float64), atol=2e-5, rtol=1e-5)
    np.testing.assert_array_equal(out, run(x, wt))  # one fixed order of operations


@pytest.mark.quick
def test_dense_empty_and_bad_shapes():
    isa = need_native_kernels()
    np.testing.assert_array_equal(dense_native(jnp.ones((4, 0), jnp.float32), jnp.ones((0, 3), jnp.float32), isa=isa),
                                  np.zeros((4, 3), np.float32))
    assert dense_native(jnp.ones((0, 5), jnp.float32), jnp.ones((5, 3), jnp.float32), isa=isa).shape == (0, 3)
    call = jax.ffi.ffi_call(native.target(DENSE_TARGET, isa), jax.ShapeDtypeStruct((4, 3), jnp.float32))
    with pytest.raises(Exception, match="do not agree"):
        jax.block_until_ready(call(jnp.ones((4, 5), jnp.float32), jnp.ones((6, 3), jnp.float32),
                                   transpose=False, threads=np.int64(1)))
