r"""Physical parameters of the arm and the base (lumped) parameters of its dynamics.

The physical parameters follow the notation of the lecture notes:

| field | meaning | unit |
| --- | --- | --- |
| `l1, l2` | link lengths | m |
| `d1, d2` | distance from joint i to the centre of mass of link i | m |
| `m1, m2` | link masses | kg |
| `I1, I2` | moment of inertia of link i about its centre of mass (z axis) | kg m^2 |
| `D1, D2` | viscous friction coefficient of joint i | N m s / rad |
| `g` | gravitational acceleration along $-y$ (`g = 0`: horizontal SCARA) | m / s^2 |

The ten physical parameters enter the dynamics only through the seven base parameters

$$a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$$

which is what identification can recover.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._checks import as_float, concrete_or_none

PHYSICAL_FIELDS: tuple[str, ...] = (
    "l1",
    "l2",
    "d1",
    "d2",
    "m1",
    "m2",
    "I1",
    "I2",
    "D1",
    "D2",
    "g",
)
"""Names of the physical parameter fields, in the order of `ArmParams`."""

BASE_PARAMETER_NAMES: tuple[str, ...] = ("M12", "m11", "m22", "D1", "D2", "g1", "g2")
"""Names of the entries of the base-parameter vector `a`."""

# Fields that must be strictly positive, and fields that must be non-negative.
_POSITIVE = ("l1", "l2", "m1", "m2", "I1", "I2")
_NON_NEGATIVE = ("d1", "d2", "D1", "D2", "g")


def _field(name: str):
    """The converter of field `name`: a float array; a `TypeError` naming the field for a value
    that is not a number (a string, `None`, an object)."""

    def convert(x: ArrayLike) -> Array:
        if isinstance(x, (str, bytes)) or x is None:
            raise TypeError(f"ArmParams.{name} must be a number or a real array; got {type(x).__name__} {x!r}")
        try:
            a = jnp.asarray(x)
        except TypeError:
            raise TypeError(
                f"ArmParams.{name} must be a number or a real array; got {type(x).__name__} {x!r}"
            ) from None
        if not (jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer) or a.dtype == bool):
            raise TypeError(f"ArmParams.{name} must be a number or a real array; got {a.dtype} array {x!r}")
        return as_float(a)

    return convert


class ArmParams(eqx.Module):
    r"""Physical parameters of the two-link planar arm (all fields are arrays).

    A single arm has scalar fields. A batch of arms has fields with one common leading shape
    (build it with [`stack_params`][]) and is mapped over with `jax.vmap`.

    With concrete values the constructor checks that lengths, masses and inertias are positive
    and that `d_i`, `D_i` and `g` are non-negative, and raises `ValueError` naming the field
    and the offending value; a value that is not a number (a string such as `"0.4"`, `None`)
    raises `TypeError` naming the field. Integers are cast to the default float type. Under
    `jit` use [`params_ok`][] instead, which returns a status.
    """

    l1: Float[Array, "*batch"] = eqx.field(converter=_field("l1"))
    l2: Float[Array, "*batch"] = eqx.field(converter=_field("l2"))
    d1: Float[Array, "*batch"] = eqx.field(converter=_field("d1"))
    d2: Float[Array, "*batch"] = eqx.field(converter=_field("d2"))
    m1: Float[Array, "*batch"] = eqx.field(converter=_field("m1"))
    m2: Float[Array, "*batch"] = eqx.field(converter=_field("m2"))
    I1: Float[Array, "*batch"] = eqx.field(converter=_field("I1"))
    I2: Float[Array, "*batch"] = eqx.field(converter=_field("I2"))
    D1: Float[Array, "*batch"] = eqx.field(converter=_field("D1"))
    D2: Float[Array, "*batch"] = eqx.field(converter=_field("D2"))
    g: Float[Array, "*batch"] = eqx.field(converter=_field("g"))

    def __check_init__(self):
        shapes = {name: jnp.shape(getattr(self, name)) for name in PHYSICAL_FIELDS}
        if len(set(shapes.values())) != 1:
            raise ValueError(
                "ArmParams: every field must have the same shape (scalars for one arm, a common "
                f"leading batch shape for a batch); got {shapes}"
            )
        validate_params(self)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch shape: `()` for a single arm."""
        return tuple(jnp.shape(self.l1))

    def replace(self, **changes: ArrayLike) -> ArmParams:
        """A copy with some fields changed (validated like the constructor)."""
        unknown = set(changes) - set(PHYSICAL_FIELDS)
        if unknown:
            raise ValueError(f"ArmParams.replace: unknown field(s) {sorted(unknown)}")
        values = {name: getattr(self, name) for name in PHYSICAL_FIELDS}
        values.update(changes)
        return ArmParams(**values)

    def astype(self, dtype) -> ArmParams:
        """The same arm with every field cast to `dtype` (e.g. `jnp.float32`)."""
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)

    def as_dict(self) -> dict[str, np.ndarray]:
        """Field name -> value as NumPy arrays (for printing and JSON)."""
        return {name: np.asarray(getattr(self, name)) for name in PHYSICAL_FIELDS}


def validate_params(p: ArmParams) -> None:
    """Raise `ValueError` naming the field (and batch index) of any invalid concrete value.

    A no-op under tracing (values unknown): use [`params_ok`][] inside `jit`.
    """
    for name in PHYSICAL_FIELDS:
        value = concrete_or_none(getattr(p, name))
        if value is None:
            continue
        bad_finite = ~np.isfinite(value)
        if name in _POSITIVE:
            bad = bad_finite | ~(value > 0)
            rule = "must be positive and finite"
        else:
            bad = bad_finite | ~(value >= 0)
            rule = "must be non-negative and finite"
        if np.any(bad):
            idx = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad))[0])
            where = "" if value.ndim == 0 else f" at batch index {idx if len(idx) > 1 else idx[0]}"
            bad_value = float(value if value.ndim == 0 else value[idx])
            raise ValueError(f"ArmParams.{name} {rule}; got {name}={bad_value!r}{where}")


def params_ok(p: ArmParams) -> Bool[Array, "*batch"]:
    """Status of the parameter check, usable under `jit` and `vmap` (True = valid).

    For a batch it is a boolean array with the batch shape, so one bad arm can be reported
    without poisoning the others.
    """
    ok = jnp.asarray(True)
    for name in PHYSICAL_FIELDS:
        x = getattr(p, name)
        ok = ok & jnp.isfinite(x) & ((x > 0) if name in _POSITIVE else (x >= 0))
    return ok


def stack_params(params: Sequence[ArmParams]) -> ArmParams:
    """Stack a list of single arms into one batched `ArmParams` (leading axis = list index)."""
    params = list(params)
    if not params:
        raise ValueError("stack_params: params must be a non-empty sequence of ArmParams")
    for i, p in enumerate(params):
        if not isinstance(p, ArmParams):
            raise ValueError(f"stack_params: params[{i}] is {type(p).__name__}, not ArmParams")
        if p.batch_shape != ():
            raise ValueError(f"stack_params: params[{i}] is already batched with shape {p.batch_shape}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)


def unstack_params(p: ArmParams) -> list[ArmParams]:
    """Inverse of [`stack_params`][] for a batch with one leading axis."""
    if len(p.batch_shape) != 1:
        raise ValueError(f"unstack_params: expected one batch axis, got shape {p.batch_shape}")
    return [jax.tree.map(lambda x, i=i: x[i], p) for i in range(p.batch_shape[0])]


def default_arm(*, dtype=None) -> ArmParams:
    r"""The built-in default arm: a vertical-plane arm under gravity.

    Link 1: 0.4 m, 5 kg, centre of mass at 0.2 m; link 2: 0.3 m, 3 kg, centre of mass at
    0.15 m (uniform rods, `I = m l^2 / 12`), viscous friction 0.5 and 0.3 N m s/rad,
    `g = 9.81` m/s^2. `default_arm().replace(g=0.0)` is the horizontal SCARA.
    """
    values = dict(
        l1=0.4,
        l2=0.3,
        d1=0.2,
        d2=0.15,
        m1=5.0,
        m2=3.0,
        I1=5.0 * 0.4**2 / 12.0,
        I2=3.0 * 0.3**2 / 12.0,
        D1=0.5,
        D2=0.3,
        g=9.81,
    )
    dtype = jnp.result_type(float) if dtype is None else dtype
    return ArmParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})


def random_arm(key: Array, shape: tuple[int, ...] = (), *, dtype=None) -> ArmParams:
    r"""Random physically valid arms, for sweeps and tests.

    Lengths in [0.2, 1] m, centre of mass at 10-90 % of the link, masses in [0.5, 10] kg,
    inertias between 0.3 and 3 times that of a uniform rod, friction in [0, 1] N m s/rad and
    `g` in [0, 9.81]. `shape` is the batch shape (`()` for one arm).
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    k = jax.random.split(key, 9)

    def u(kk, lo, hi):
        return jax.random.uniform(kk, shape, dtype, lo, hi)

    l1, l2 = u(k[0], 0.2, 1.0), u(k[1], 0.2, 1.0)
    m1, m2 = u(k[2], 0.5, 10.0), u(k[3], 0.5, 10.0)
    d1, d2 = l1 * u(k[4], 0.1, 0.9), l2 * u(k[5], 0.1, 0.9)
    s = u(k[6], 0.3, 3.0)
    kf = jax.random.split(k[7], 3)
    return ArmParams(
        l1=l1,
        l2=l2,
        d1=d1,
        d2=d2,
        m1=m1,
        m2=m2,
        I1=s * m1 * l1**2 / 12.0,
        I2=u(kf[0], 0.3, 3.0) * m2 * l2**2 / 12.0,
        D1=u(kf[1], 0.0, 1.0),
        D2=u(kf[2], 0.0, 1.0),
        g=u(k[8], 0.0, 9.81),
    )


def base_parameters(p: ArmParams) -> Float[Array, "*batch 7"]:
    r"""The base parameters $a = [M_{12}, m_{11}, m_{22}, D_1, D_2, g_1, g_2]$.

    $$M_{12} = m_2 l_1 d_2,\quad m_{11} = m_1 d_1^2 + m_2 (l_1^2 + d_2^2) + I_1 + I_2,\quad
    m_{22} = m_2 d_2^2 + I_2,\quad g_1 = (m_1 d_1 + m_2 l_1) g,\quad g_2 = m_2 d_2 g$$

    **Arguments:** `p`, the physical parameters (any batch shape).

    **Returns:** the vector `a` with the batch shape of `p` and a trailing axis of 7.
    """
    if not isinstance(p, ArmParams):
        raise ValueError(f"base_parameters: p must be ArmParams, got {type(p).__name__}")
    M12 = p.m2 * p.l1 * p.d2
    m11 = p.m1 * p.d1**2 + p.m2 * (p.l1**2 + p.d2**2) + p.I1 + p.I2
    m22 = p.m2 * p.d2**2 + p.I2
    g1 = (p.m1 * p.d1 + p.m2 * p.l1) * p.g
    g2 = p.m2 * p.d2 * p.g
    return jnp.stack([M12, m11, m22, p.D1, p.D2, g1, g2], axis=-1)


def as_base_parameters(p: ArmParams | ArrayLike, *, name: str = "p") -> Float[Array, "*batch 7"]:
    """`base_parameters(p)` for an `ArmParams`, or `p` itself checked to end in 7 entries.

    Lets the closed-form dynamics run on the true arm or on an estimate `a_hat`.
    """
    if isinstance(p, ArmParams):
        return base_parameters(p)
    a = jnp.asarray(p)
    if a.ndim < 1 or a.shape[-1] != 7:
        raise ValueError(
            f"{name} must be ArmParams or a base-parameter vector of shape (7,) "
            f"[{', '.join(BASE_PARAMETER_NAMES)}]; got shape {a.shape}"
        )
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    return a


def is_physically_consistent(
    a: Float[ArrayLike, "*batch 7"], *, require_friction: bool = True
) -> Bool[Array, "*batch"]:
    r"""Whether base parameters describe a physically realizable arm.

    `M(q)` is positive definite for every `q` exactly when $m_{22} > 0$ and
    $m_{22} (m_{11} - m_{22}) > M_{12}^2$ (the minimum over $q_2$ of $\det M(q)$).
    With `require_friction`, also $D_1, D_2 \ge 0$ (a passive joint cannot add energy).
    Works under `jit`/`vmap`; returns a boolean with the batch shape.
    """
    a = as_base_parameters(a, name="a")
    M12, m11, m22, D1, D2 = a[..., 0], a[..., 1], a[..., 2], a[..., 3], a[..., 4]
    ok = (m22 > 0) & (m22 * (m11 - m22) > M12**2) & jnp.all(jnp.isfinite(a), axis=-1)
    if require_friction:
        ok = ok & (D1 >= 0) & (D2 >= 0)
    return ok


def check_base_parameters(a: Float[ArrayLike, "7"], *, require_friction: bool = True) -> None:
    """Raise `ValueError` explaining which consistency condition a concrete `a` violates."""
    a = concrete_or_none(as_base_parameters(a, name="a"))
    if a is None:
        raise ValueError("check_base_parameters needs concrete values; use is_physically_consistent")
    flat = a.reshape(-1, 7)
    for i, row in enumerate(flat):
        where = "" if a.ndim == 1 else f" (batch element {i})"
        vals = dict(zip(BASE_PARAMETER_NAMES, row.tolist(), strict=True))
        if not np.all(np.isfinite(row)):
            raise ValueError(f"base parameters are not finite{where}: {vals}")
        if not vals["m22"] > 0:
            raise ValueError(f"base parameters inconsistent{where}: m22={vals['m22']!r} must be > 0")
        with np.errstate(over="ignore", invalid="ignore"):  # a huge value is inconsistent, not an OverflowError
            m = np.asarray(row, np.float64)
            det = float(m[2] * (m[1] - m[2]) - m[0] ** 2)
        if not (det > 0 and np.isfinite(det)):
            raise ValueError(
                f"base parameters inconsistent{where}: m22*(m11-m22) - M12^2 = {det!r} must be finite and > 0 "
                "(M(q) is not positive definite for every q)"
            )
        if require_friction:
            for nm in ("D1", "D2"):
                if not vals[nm] >= 0:
                    raise ValueError(f"base parameters inconsistent{where}: {nm}={vals[nm]!r} < 0")


def consistent_from_theta(theta: Float[Array, "7"]) -> Float[Array, "7"]:
    r"""Map unconstrained $\theta$ to a physically consistent $a$:

    $$M_{12} = \theta_0,\quad m_{22} = \mathrm{sp}(\theta_2),\quad
    m_{11} = m_{22} + (M_{12}^2 + \mathrm{sp}(\theta_1))/m_{22},\quad D = \mathrm{sp}(\theta_{3:5}),\quad
    g = \theta_{5:7}$$

    with $\mathrm{sp}$ the softplus: every $\theta$ gives $m_{22} > 0$ and
    $m_{22}(m_{11} - m_{22}) > M_{12}^2$ (gradient fitting and output error optimize $\theta$)."""
    M12 = theta[0]
    m22 = jax.nn.softplus(theta[2])
    m11 = m22 + (M12**2 + jax.nn.softplus(theta[1])) / m22
    D = jax.nn.softplus(theta[3:5])
    return jnp.concatenate([jnp.stack([M12, m11, m22]), D, theta[5:7]])


def _softplus_inv(x):
    x = jnp.maximum(x, 1e-12)
    return x + jnp.log(-jnp.expm1(-x))


def theta_from_consistent(a: Float[Array, "7"]) -> Float[Array, "7"]:
    """Inverse of [`consistent_from_theta`][] (inputs are clipped into the consistent set)."""
    M12, m11, m22 = a[0], a[1], a[2]
    m22 = jnp.maximum(m22, 1e-9)
    margin = jnp.maximum(m22 * (m11 - m22) - M12**2, 1e-9 * m22**2)
    return jnp.concatenate([jnp.stack([M12, _softplus_inv(margin), _softplus_inv(m22)]), _softplus_inv(a[3:5]), a[5:7]])
