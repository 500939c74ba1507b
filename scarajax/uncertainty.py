r"""The uncertainty model of the robustness studies and its draws: perturbed plants around a
nominal arm, and identified models around an estimate.

**Draws.** Sample `i` depends only on `(key, i)` (through `jax.random.fold_in` of the key's
two streams, parameters and sensor noise, with `i`), never on the chunk it falls in or on the
device that runs it: chunked, unchunked and sharded runs draw the same plants, bit for bit,
and their results agree to rounding. A parameter with relative uncertainty $r$ is

$$p = \bar p\,(1 + r u),\qquad u \sim \mathcal U(-1, 1)\ \text{or}\ \mathcal N(0, 1),$$

with $u$ drawn in float32 and cast to the nominal arm's precision, so that one key draws the same
plants (to float32 rounding) with `jax_enable_x64` on or off (24 random bits per factor, far
finer than any parameter uncertainty). The sampled-data sensor's noise, drawn inside the
simulation in the working precision, is not shared between precisions. A factor $1 + r u$
that would make the arm unphysical (a length, mass or inertia below
`min_factor` of nominal, a centre-of-mass distance or friction $< 0$) is redrawn, field by
field, or clipped (see [`Uncertainty`][]); how many draws needed either is reported.

**Payload.** A point mass $m_p \sim \mathcal U[0, m_{p,\max}]$ at the tip of link 2 (distance
$l_2$ from joint 2) is folded into link 2 exactly, by [`with_payload`][]:

$$m_2' = m_2 + m_p,\quad d_2' = \frac{m_2 d_2 + m_p l_2}{m_2 + m_p},\quad
I_2' = I_2 + m_2 (d_2 - d_2')^2 + m_p (l_2 - d_2')^2 = I_2 + \frac{m_2 m_p}{m_2 + m_p}(l_2 - d_2)^2$$

(parallel-axis theorem about the new centre of mass), so the composite has the same mass,
first and second moments about joint 2 as link 2 plus the point mass.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Key, PRNGKeyArray

from ._checks import as_float, check_count, check_key, concrete_or_none
from .params import ArmParams, is_physically_consistent
from .simulation import Sensor

UNCERTAIN_FIELDS: tuple[str, ...] = ("l1", "l2", "d1", "d2", "m1", "m2", "I1", "I2", "D1", "D2")
"""The physical parameters that [`Uncertainty`][] can perturb (`g` is taken as known)."""

_POSITIVE = frozenset({"l1", "l2", "m1", "m2", "I1", "I2"})


class Uncertainty(eqx.Module):
    r"""What is uncertain about the plant, for [`sample_plants`][] and [`monte_carlo`][].

    **Fields:**
    - `l1, l2, d1, d2, m1, m2, I1, I2, D1, D2`: relative uncertainty $r \ge 0$ of each physical
      parameter (a fraction: `0.2` is 20 %); `0` (the default) keeps the nominal value.
      [`Uncertainty.all`][] sets several at once.
    - `distribution`: `"uniform"`, the factor $1 + r u$ with $u \sim \mathcal U(-1, 1)$
      ($\pm r$), or `"normal"`, $u \sim \mathcal N(0, 1)$ (standard deviation $r$).
    - `payload_max`: a point mass uniform in `[0, payload_max]` kg at the tip of link 2 (see
      [`with_payload`][]); `0` for none.
    - `sensor`: a [`Sensor`][] (encoder counts per revolution, angle-noise standard deviation,
      velocity estimate) to run every sample as sampled-data control through it, or `None`
      for continuous control with exact measurements. Its `key` is not used: each sample's
      noise key is drawn from the Monte Carlo key and the sample index.
    - `min_factor`: the smallest factor a length, mass or inertia may get (default 0.01, i.e.
      1 % of nominal: smaller is physical in name only and makes the dynamics stiff); a
      centre-of-mass distance or friction factor may go down to 0.
    - `invalid`: what to do with a factor below that: `"resample"` (the default) redraws the
      field up to `max_resample` times (static) and keeps the first valid draw, which samples
      the distribution truncated to the valid range, clipping only if none was valid;
      `"clip"` clips it to the floor at once.

    A uniform uncertainty of at most `1 - min_factor` never needs either.

    Values are checked when concrete (`ValueError` naming the field); the numeric fields are
    array leaves, so an uncertainty level can be vmapped or differentiated like any other.
    """

    l1: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    l2: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    d1: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    d2: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    m1: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    m2: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    I1: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    I2: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    D1: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    D2: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    payload_max: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    sensor: Sensor | None = None
    min_factor: Float[Array, ""] = eqx.field(converter=as_float, default=0.01)
    distribution: Literal["uniform", "normal"] = eqx.field(static=True, default="uniform")
    invalid: Literal["resample", "clip"] = eqx.field(static=True, default="resample")
    max_resample: int = eqx.field(static=True, default=32)

    def __check_init__(self):
        if self.distribution not in ("uniform", "normal"):
            raise ValueError(f"Uncertainty: distribution must be 'uniform' or 'normal'; got {self.distribution!r}")
        if self.invalid not in ("resample", "clip"):
            raise ValueError(f"Uncertainty: invalid must be 'resample' or 'clip'; got {self.invalid!r}")
        if not (isinstance(self.max_resample, (int, np.integer)) and self.max_resample >= 0):
            raise ValueError(f"Uncertainty: max_resample must be a non-negative integer; got {self.max_resample!r}")
        if self.sensor is not None and not isinstance(self.sensor, Sensor):
            raise ValueError(f"Uncertainty: sensor must be a Sensor or None; got {type(self.sensor).__name__}")
        for name in (*UNCERTAIN_FIELDS, "payload_max", "min_factor"):
            x = getattr(self, name)
            if jnp.shape(x) != ():
                raise ValueError(f"Uncertainty: {name} must be a scalar; got shape {jnp.shape(x)}")
            v = concrete_or_none(x)
            if v is not None and not (np.isfinite(v) and v >= 0):
                what = "a non-negative mass (kg)" if name == "payload_max" else "a non-negative fraction"
                raise ValueError(f"Uncertainty: {name} must be {what}; got {name}={float(v)!r}")
        f = concrete_or_none(self.min_factor)
        if f is not None and not f > 0:
            raise ValueError(f"Uncertainty: min_factor must be positive; got min_factor={float(f)!r}")

    @classmethod
    def all(cls, r: float, *, fields: Sequence[str] = UNCERTAIN_FIELDS, **kwargs) -> Uncertainty:
        """The same relative uncertainty `r` on every field in `fields` (default: all ten);
        other keyword arguments are passed on (`distribution`, `payload_max`, `sensor`, ...)."""
        unknown = sorted(set(fields) - set(UNCERTAIN_FIELDS))
        if unknown:
            raise ValueError(f"Uncertainty.all: fields must be among {UNCERTAIN_FIELDS}; got {unknown}")
        return cls(**{name: r for name in fields}, **kwargs)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready description."""
        d: dict[str, Any] = {name: float(getattr(self, name)) for name in UNCERTAIN_FIELDS}
        d.update(
            payload_max=float(self.payload_max),
            distribution=self.distribution,
            invalid=self.invalid,
            max_resample=int(self.max_resample),
            min_factor=float(self.min_factor),
        )
        if self.sensor is None:
            d["sensor"] = None
        else:
            d["sensor"] = dict(
                counts_per_rev=np.asarray(self.sensor.counts_per_rev).tolist(),
                noise_std=np.asarray(self.sensor.noise_std).tolist(),
                velocity=self.sensor.velocity,
            )
        return d


def with_payload(p: ArmParams, m_payload: Float[ArrayLike, "*batch"]) -> ArmParams:
    r"""Link 2 with a point mass `m_payload` (kg) at its tip folded in, exactly.

    $$m_2' = m_2 + m_p,\quad d_2' = \frac{m_2 d_2 + m_p l_2}{m_2 + m_p},\quad
    I_2' = I_2 + \frac{m_2 m_p}{m_2 + m_p}(l_2 - d_2)^2$$

    The last is $I_2 + m_2(d_2 - d_2')^2 + m_p(l_2 - d_2')^2$, the parallel-axis theorem
    about the new centre of mass. `m_payload = 0` returns the arm unchanged (bit for bit).
    Works on any batch shape and under `jit`/`vmap`; a concrete negative mass raises.

    **Arguments:** `p`, the arm; `m_payload`, the point mass (broadcast against `p`).

    **Returns:** the arm with `m2, d2, I2` replaced.
    """
    if not isinstance(p, ArmParams):
        raise ValueError(f"with_payload: p must be ArmParams, got {type(p).__name__}")
    mp = jnp.asarray(m_payload, p.m2.dtype)
    v = concrete_or_none(mp)
    if v is not None and not np.all(np.isfinite(v) & (v >= 0)):
        raise ValueError(f"with_payload: m_payload must be a non-negative mass (kg); got {np.asarray(v).tolist()}")
    m2 = p.m2 + mp
    d2 = (p.m2 * p.d2 + mp * p.l2) / m2
    I2 = p.I2 + p.m2 * mp / m2 * (p.l2 - p.d2) ** 2
    loaded = mp > 0
    m2, d2, I2 = (jnp.where(loaded, new, old) for new, old in ((m2, p.m2), (d2, p.d2), (I2, p.I2)))
    return eqx.tree_at(lambda a: (a.m2, a.d2, a.I2), p, (m2, d2, I2))


class DrawInfo(eqx.Module):
    """What one draw reports besides the plant: the payload (kg), whether some factor was
    redrawn, whether some factor was clipped."""

    payload: Float[Array, ""]
    resampled: Bool[Array, ""]  # some field needed a redraw
    clipped: Bool[Array, ""]  # some field was clipped


def draw_keys(key: PRNGKeyArray) -> Key[Array, "2"]:
    """The two streams of the draws, `(parameters and payload, sensor noise)`, from the user's key."""
    return jax.random.split(key, 2)


def draw_plant(nominal: ArmParams, u: Uncertainty, bases: Key[Array, "2"], i: Int[Array, ""]):
    """Plant `i` of the draws: `(plant, noise_key, DrawInfo)`, a function of `(bases, i)` only.

    All the numbers of one draw come from one `uniform` call on one folded key: a
    `(tries, fields + 1)` array in `(-1, 1)`, row `a` the `a`-th attempt, the extra column of
    row 0 the payload.
    """
    dtype = nominal.m2.dtype
    k_par, k_noise = jax.vmap(jax.random.fold_in, in_axes=(0, None))(bases, i)
    n_f = len(UNCERTAIN_FIELDS)
    tries = 1 + (u.max_resample if u.invalid == "resample" else 0)
    # drawn in float32 whatever the working precision (`jax.random` turns 32 random bits into a
    # float32 and 64 into a float64: the same key would draw other plants with x64 on), then cast
    lo = jnp.nextafter(jnp.float32(-1.0), jnp.float32(0.0))  # open interval, as jax.random.normal
    # drawn flat and reshaped: a vmapped draw of a 2-d shape compiled ~20x slower on CPU
    unit = jax.random.uniform(k_par, (tries * (n_f + 1),), jnp.float32, lo, 1.0).astype(dtype).reshape(tries, n_f + 1)
    z = unit[:, :n_f]
    if u.distribution == "normal":
        z = np.sqrt(2.0).astype(dtype) * jax.lax.erf_inv(z)
    r = jnp.stack([getattr(u, f) for f in UNCERTAIN_FIELDS]).astype(dtype)
    positive = np.array([f in _POSITIVE for f in UNCERTAIN_FIELDS])
    factors = 1 + r * z  # (tries, fields)
    floor = jnp.where(positive, u.min_factor.astype(dtype), jnp.zeros((), dtype))
    valid = factors >= floor
    first = jnp.argmax(valid, axis=0)  # the first valid attempt per field (0 if none)
    any_valid = jnp.any(valid, axis=0)
    factor = jnp.take_along_axis(factors, first[None], axis=0)[0]
    factor = jnp.where(any_valid, factor, jnp.maximum(factor, floor))
    plant = eqx.tree_at(
        lambda p: tuple(getattr(p, f) for f in UNCERTAIN_FIELDS),
        nominal,
        tuple(getattr(nominal, f) * factor[j] for j, f in enumerate(UNCERTAIN_FIELDS)),
    )
    m_p = u.payload_max.astype(dtype) * (0.5 + 0.5 * unit[0, n_f])  # uniform in [0, payload_max)
    plant = with_payload(plant, m_p)
    info = DrawInfo(payload=m_p, resampled=jnp.any(first > 0), clipped=~jnp.all(any_valid))
    return plant, k_noise, info


def check_nominal(nominal, func: str) -> None:
    if not isinstance(nominal, ArmParams):
        raise ValueError(f"{func}: nominal must be ArmParams, got {type(nominal).__name__}")
    if nominal.batch_shape != ():
        raise ValueError(f"{func}: nominal must be one arm; got a batch of shape {nominal.batch_shape}")


@eqx.filter_jit
def _sample(nominal, uncertainty, bases, idx):
    plants, _, info = jax.vmap(lambda i: draw_plant(nominal, uncertainty, bases, i))(idx)
    return plants, info


def sample_plants(
    nominal: ArmParams,
    uncertainty: Uncertainty,
    key: PRNGKeyArray,
    n: int,
    *,
    start: int = 0,
    return_info: bool = False,
) -> ArmParams | tuple[ArmParams, dict[str, Array]]:
    r"""Draw `n` perturbed plants: samples `start, ..., start + n - 1` of the draws from `key`.

    Sample `i` depends only on `(key, i)`, so `sample_plants(..., n=10)` equals the two halves
    `sample_plants(..., n=5)` and `sample_plants(..., n=5, start=5)` concatenated, and
    [`monte_carlo`][] draws the same plants whatever its chunks and devices. The draws are
    made in float32 and cast, so a float32 and a float64 nominal arm (or x64 off and on) get
    the same plants to float32 rounding.

    **Arguments:**
    - `nominal`: the nominal arm (one arm).
    - `uncertainty`: an [`Uncertainty`][].
    - `key`: a PRNG key; `n`: number of plants; `start`: index of the first.
    - `return_info`: also return, per plant, `payload` (kg), `resampled` (a factor had to be
      redrawn) and `clipped` (a factor was clipped).

    **Returns:** an `ArmParams` batch of shape `(n,)` (every member physically valid), and the
    info dict if asked for.
    """
    check_nominal(nominal, "sample_plants")
    if not isinstance(uncertainty, Uncertainty):
        raise ValueError(f"sample_plants: uncertainty must be an Uncertainty, got {type(uncertainty).__name__}")
    check_key(key, "sample_plants")
    n = check_count(n, "n", "sample_plants")
    start = check_count(start, "start", "sample_plants", minimum=0)
    if start + n > np.iinfo(np.int32).max:
        raise ValueError(f"sample_plants: start + n must be below 2**31; got {start + n}")
    idx = jnp.arange(start, start + n, dtype=jnp.int32)
    plants, info = _sample(nominal, uncertainty, draw_keys(key), idx)
    if return_info:
        return plants, dict(payload=info.payload, resampled=info.resampled, clipped=info.clipped)
    return plants


def models_around(a: Array, spread: float, n: int, key: Array) -> Float[Array, "n 7"]:
    """`n` physically consistent base-parameter vectors `a (1 + spread u)`, `u ~ U(-1, 1)` per
    entry (draws that are not consistent are discarded and drawn again)."""
    out, k = [], 0
    while len(out) < n:
        u = jax.random.uniform(jax.random.fold_in(key, k), (4 * n, 7), minval=-1.0, maxval=1.0)
        cand = np.asarray(a) * (1 + spread * np.asarray(u))
        ok = np.asarray(jax.vmap(is_physically_consistent)(jnp.asarray(cand)))
        out.extend(cand[ok])
        k += 1
        if k > 100:
            raise ValueError(f"models_around: no consistent draws within +-{spread} of {np.asarray(a).tolist()}")
    return jnp.asarray(np.stack(out[:n]))
