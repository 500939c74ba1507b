r"""A vectorizable float64 `sincos` for the hot dynamics (internal).

Why: on CPU, XLA lowers float64 `sin`/`cos` to a scalar libm-style routine per element
(~10 ns each here, against ~0.2 ns for a multiply-add), so the four trigonometric calls of one
evaluation of the arm's dynamics cost several times all its arithmetic: a batched RK4 rollout
spent over 80 % of its time in them. This module computes `sin` and `cos` together from one
argument reduction with plain multiply-adds and selects, which XLA fuses with the surrounding
arithmetic and vectorizes.

The algorithm is fdlibm's (as in FreeBSD's `k_sin.c`, `k_cos.c`, `e_rem_pio2.c`):
Cody-Waite reduction $x = n\pi/2 + r$, $|r| \le \pi/4$, with $\pi/2$ split in two 33-bit
parts and a 53-bit tail (each product $n\cdot$part is exact for $|n| < 2^{20}$; fdlibm's third
round after a large cancellation is left out, see the function), the reduced argument kept as a
double-double $r = y_0 + y_1$, then the minimax kernels on $[-\pi/4, \pi/4]$ and the quadrant
of $n$. Accuracy: within 1 ulp of the exact value for $|x| < 2^{19}\pi/2 \approx 8\cdot10^5$
(checked against libm in the tests); beyond that (fdlibm switches to Payne-Hanek there) the
result is that of an argument within about one ulp of $x$, far below any meaningful angle, up
to $|x| = 10^{16}$ ($10^7$ in float32), where a float's spacing reaches a radian; beyond, and
for non-finite inputs, NaN (`jnp.sin` would still give a value there, of an angle no float
can hold to a radian).

float32 gets the same treatment, with a float32 reduction and Cephes' kernels (see
`_sincos_f32`); other dtypes (float16, complex) use `jnp.sin`/`jnp.cos`.
Derivatives are exact (`d sin = cos dx`, `d cos = -sin dx`) through a custom JVP, so
gradients do not differentiate the polynomial approximation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

# Argument reduction constants (fdlibm e_rem_pio2.c).
_INVPIO2 = 6.36619772367581382433e-01  # 2/pi
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of pi/2
_PIO2_2 = 6.07710050630396597660e-11  # second 33 bits of pi/2
_PIO2_2T = 2.02226624879595063154e-21  # pi/2 - (_PIO2_1 + _PIO2_2)

# Minimax kernels on [-pi/4, pi/4] (fdlibm k_sin.c, k_cos.c).
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


def _by_quadrant(fn: Array, ks: Array, kc: Array) -> tuple[Array, Array]:
    """`(sin, cos)` from the kernels on the reduced argument and the multiple `fn` of pi/2:
    the quadrant `fn` mod 4, in floating point (exact; no integer conversion that could
    overflow), picks and signs them."""
    quad = fn - 4 * jnp.floor(fn * 0.25)
    odd = (quad == 1) | (quad == 3)
    s = jnp.where(odd, kc, ks)
    c = jnp.where(odd, ks, kc)
    s = jnp.where(quad >= 2, -s, s)
    c = jnp.where((quad == 1) | (quad == 2), -c, c)
    return s, c


def _sincos_f64(x: Array) -> tuple[Array, Array]:
    fn = jnp.round(x * _INVPIO2)  # nearest multiple of pi/2 (ties to even: either is fine)
    # Cody-Waite in two rounds, each subtracting the next 33-bit part of pi/2. r1 is exact;
    # round 2 keeps its rounding error in w2, so (r2, w2) carries pi/2 to 33 + 33 + 53 bits:
    # for |n| < 2^20 the reduced argument's absolute error is below 2^-99, and no double lies
    # closer to a multiple of pi/2 than about 2^-61 |x| (the Kahan-McDonald bound), so its
    # relative error stays below 2^-57 even in the worst cancellation, within the 1 ulp the
    # tests check. (fdlibm adds a third round after a large cancellation, for its last ulp;
    # dropped here, as a select costs both branches: 13 of ~85 operations per call.)
    r1 = x - fn * _PIO2_1
    w = fn * _PIO2_2
    r = r1 - w
    w = fn * _PIO2_2T - ((r1 - r) - w)
    y0 = r - w  # the reduced argument as a double-double y0 + y1, |y0| <= pi/4
    y1 = (r - y0) - w

    z = y0 * y0
    zz = z * z
    # sin kernel with the tail y1
    rs = _S2 + z * (_S3 + z * _S4) + z * zz * (_S5 + z * _S6)
    v = z * y0
    ks = y0 - ((z * (0.5 * y1 - v * rs) - y1) - v * _S1)
    # cos kernel with the tail y1
    rc = z * (_C1 + z * (_C2 + z * _C3)) + zz * zz * (_C4 + z * (_C5 + z * _C6))
    hz = 0.5 * z
    wc = 1.0 - hz
    kc = wc + (((1.0 - wc) - hz) + (z * rc - y0 * y1))

    return _by_quadrant(fn, ks, kc)


# float32: Cody-Waite reduction by pi/2 in four float32 parts (the first three of 11 bits, so
# each product n * part is exact for |n| < 2^13, i.e. |x| < 1.2e4; together pi/2 to ~63 bits),
# then Cephes' sinf/cosf minimax kernels on [-pi/4, pi/4].
_F32_PIO2 = (1.5703125, 4.837512969970703e-04, 7.549533620476723e-08, 2.5633440682570896e-12)
_F32_S = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_F32_C = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _sincos_f32(x: Array) -> tuple[Array, Array]:
    """Why by hand for float32 too: XLA's float32 `sin` and `cos` are vectorized, but each does
    its own reduction and, being "expensive" operations, each becomes a loop of its own: a
    batched float32 rollout ran at 0.4x the float64 one (measured), and at 2.9x it with this.
    Accuracy for |x| < 1.2e4: within 3 ulp of the exact value (at most 2.3 ulp measured on 10^6
    random and worst-case arguments, checked in the tests), against XLA's 0.6; beyond, the
    products n * part are no longer exact and the error grows with |x|."""
    f = x.dtype.type
    fn = jnp.round(x * f(2 / 3.141592653589793))
    r = x
    for part in _F32_PIO2:
        r = r - fn * f(part)
    z = r * r
    ks = r + r * z * (f(_F32_S[0]) + z * (f(_F32_S[1]) + z * f(_F32_S[2])))
    kc = f(1.0) - f(0.5) * z + z * z * (f(_F32_C[0]) + z * (f(_F32_C[1]) + z * f(_F32_C[2])))
    return _by_quadrant(fn, ks, kc)


# Beyond these |x| the reductions above no longer hold (the products n * part stop being close
# to exact, and the result would leave [-1, 1]); there a float's own rounding already exceeds a
# radian (ulp(1e16) = 2 in float64, ulp(1e7) = 1 in float32), so no angle is meant: NaN, not a
# wrong number that looks right. Below them the error stays under the argument's own rounding
# (measured: 2e-10 ulp(x) at 1e16 in float64, 1e-4 ulp(x) at 1e7 in float32).
_LIMIT = {jnp.dtype(jnp.float64): 1e16, jnp.dtype(jnp.float32): 1e7}


@jax.custom_jvp
def _sincos_fast(x: Array) -> tuple[Array, Array]:
    s, c = _sincos_f64(x) if x.dtype == jnp.float64 else _sincos_f32(x)
    far = jnp.abs(x) > _LIMIT[jnp.dtype(x.dtype)]
    return jnp.where(far, jnp.nan, s), jnp.where(far, jnp.nan, c)


@_sincos_fast.defjvp
def _sincos_fast_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos_fast(x)
    return (s, c), (c * dx, -s * dx)


# jit-wrapped so that JAX traces the rule once per argument shape instead of at every call
# site: it took ~20 % off the time to trace a gradient through a batched simulation
_sincos_fast_jit = jax.jit(_sincos_fast)


def sincos(x: ArrayLike) -> tuple[Array, Array]:
    """`(sin(x), cos(x))` elementwise; fast and vectorizable for float64 and float32 (see the module)."""
    x = jnp.asarray(x)
    if x.dtype in (jnp.float64, jnp.float32):
        return _sincos_fast_jit(x)
    return jnp.sin(x), jnp.cos(x)
