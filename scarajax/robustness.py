r"""Monte Carlo robustness: run a controller on many perturbed plants and summarize how it fares.

A draw perturbs the nominal arm's physical parameters by relative amounts, adds a payload at
the tip, and gives the sampled-data sensor its own noise. [`monte_carlo`][] simulates the
drawn plants in closed loop as one jit-compiled, vmapped batch per chunk, reduces every run
inside the chunk to a few numbers (RMS, maximum and final tracking error, peak torque, a
divergence flag and time), and keeps only those and their summary, so `n = 10^6` runs in
bounded memory.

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

**Devices.** The batch axis of every chunk is sharded over a `jax.sharding.Mesh` (by default
over `jax.devices()`) with `NamedSharding(mesh, PartitionSpec(<all mesh axes>))`, the chunk
padded to a multiple of the device count. The same call therefore runs on one CPU, on several
GPUs, and on several hosts: call `jax.distributed.initialize()` on every host first and then
the same `monte_carlo(...)` on every host (SPMD). Every chunk's inputs are built with
`jax.make_array_from_callback`, which asks each process only for the shards its own devices
hold (the draw indices are a function of the chunk, so every process can produce them), and
the per-sample results are replicated at the end of the chunk, so every host ends with all of
them. One jitted function is compiled per chunk shape and reused for every chunk. (On CPU
hosts, JAX needs `jax.config.update("jax_cpu_collectives_implementation", "gloo")` before
`jax.distributed.initialize()` for the cross-process collectives; the tests run the call in
two such processes of two devices each and get the single-process results.)
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from ._checks import concrete_or_none
from .control.base import Controller
from .files import jsonable as _jsonable
from .params import ArmParams
from .simulation import Sensor, Trajectory, horizon, simulate
from .tracking import tracking_error
from .trajectories import JointReference

UNCERTAIN_FIELDS: tuple[str, ...] = ("l1", "l2", "d1", "d2", "m1", "m2", "I1", "I2", "D1", "D2")
"""The physical parameters that [`Uncertainty`][] can perturb (`g` is taken as known)."""

METRICS: tuple[str, ...] = ("rms_error", "max_error", "final_error", "peak_torque")
"""The per-sample metrics, in this order: RMS, maximum and final norm of the tracking error
(rad for a joint-space controller, m for a task-space one) and the peak absolute torque (N m)."""

QUANTILES: tuple[float, ...] = (0.05, 0.5, 0.95, 0.99)
"""Default quantiles of the summary."""

# A factor must be at least `min_factor` for these fields (the others, d_i and D_i, at least 0).
_POSITIVE = frozenset({"l1", "l2", "m1", "m2", "I1", "I2"})


def _float(x: ArrayLike) -> Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


# --------------------------------------------------------------------------------------------
# The uncertainty model and the draws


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

    l1: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    l2: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    d1: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    d2: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    m1: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    m2: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    I1: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    I2: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    D1: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    D2: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    payload_max: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    sensor: Sensor | None = None
    min_factor: Float[Array, ""] = eqx.field(converter=_float, default=0.01)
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


class _Draw(eqx.Module):
    """What one draw reports besides the plant."""

    payload: Float[Array, ""]
    resampled: Bool[Array, ""]  # some field needed a redraw
    clipped: Bool[Array, ""]  # some field was clipped


def _base_keys(key: PRNGKeyArray) -> PRNGKeyArray:
    """The two streams of the draws, `(parameters and payload, sensor noise)`, from the user's key."""
    return jax.random.split(key, 2)


def _draw(nominal: ArmParams, u: Uncertainty, bases: PRNGKeyArray, i: Int[Array, ""]):
    """Plant `i` of the draws: `(plant, noise_key, _Draw)`, a function of `(bases, i)` only.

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
    info = _Draw(payload=m_p, resampled=jnp.any(first > 0), clipped=~jnp.all(any_valid))
    return plant, k_noise, info


def _check_key(key, func: str) -> None:
    if isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"{func}: key must be a single PRNG key; got a key array of shape {key.shape}")
        return
    shape, dtype = jnp.shape(key), jnp.result_type(key)
    if shape != (2,) or dtype != jnp.uint32:
        raise ValueError(f"{func}: key must be a PRNG key (jax.random.key(seed)); got shape {shape}, dtype {dtype}")


def _check_count(x, name: str, func: str, *, minimum: int = 1) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < minimum:
        raise ValueError(f"{func}: {name} must be an integer >= {minimum}; got {name}={x!r}")
    return int(x)


def _check_nominal(nominal, func: str) -> None:
    if not isinstance(nominal, ArmParams):
        raise ValueError(f"{func}: nominal must be ArmParams, got {type(nominal).__name__}")
    if nominal.batch_shape != ():
        raise ValueError(f"{func}: nominal must be one arm; got a batch of shape {nominal.batch_shape}")


@eqx.filter_jit
def _sample(nominal, uncertainty, bases, idx):
    plants, _, info = jax.vmap(lambda i: _draw(nominal, uncertainty, bases, i))(idx)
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
    _check_nominal(nominal, "sample_plants")
    if not isinstance(uncertainty, Uncertainty):
        raise ValueError(f"sample_plants: uncertainty must be an Uncertainty, got {type(uncertainty).__name__}")
    _check_key(key, "sample_plants")
    n = _check_count(n, "n", "sample_plants")
    start = _check_count(start, "start", "sample_plants", minimum=0)
    if start + n > np.iinfo(np.int32).max:
        raise ValueError(f"sample_plants: start + n must be below 2**31; got {start + n}")
    idx = jnp.arange(start, start + n, dtype=jnp.int32)
    plants, info = _sample(nominal, uncertainty, _base_keys(key), idx)
    if return_info:
        return plants, dict(payload=info.payload, resampled=info.resampled, clipped=info.clipped)
    return plants


# --------------------------------------------------------------------------------------------
# Per-run metrics


def trajectory_metrics(traj: Trajectory, *, max_state: float = 1e4, measured: bool = False) -> dict[str, Array]:
    r"""Reduce one simulated run to the numbers of [`METRICS`][] plus `diverged`, `solver_ok`
    and `t_diverged`.

    With $e_k$ the norm of the tracking error ([`tracking_error`][scarajax.tracking.tracking_error],
    from the true state, or from the measured angles with `measured=True`) at the saved times:
    `rms_error` $= \sqrt{\mathrm{mean}_k\, e_k^2}$, `max_error` $= \max_k e_k$, `final_error`
    the last $e_k$, `peak_torque` $= \max_{k,j} |\tau_{kj}|$ (the applied, saturated torque).

    A run that diverged (`traj.diverged`, or a saved state beyond `max_state`, a non-finite
    torque or tracking error) or whose solver failed (`traj.solver_ok` false) has every metric
    NaN and `diverged` true: it did not track, and a number measured over its part before the
    failure (often a single sample, with zero error) would read as a perfect run. `t_diverged`
    is the first saved time at which the state, the applied torque or the tracking error was
    non-finite or the state beyond `max_state`; NaN for a run that left no such saved state.
    Gradients stay NaN-free for the runs that did not fail.
    """
    q, qd, tau = traj.q, traj.qd, traj.tau
    valid = jnp.all(jnp.isfinite(q), -1) & jnp.all(jnp.isfinite(qd), -1) & jnp.all(jnp.isfinite(tau), -1)
    valid = valid & (jnp.max(jnp.abs(q), -1) <= max_state) & (jnp.max(jnp.abs(qd), -1) <= max_state)
    for leaf in jax.tree.leaves(traj.z):
        valid = valid & jnp.all(jnp.isfinite(leaf), axis=tuple(range(1, jnp.ndim(leaf))))
    e = tracking_error(traj, measured=measured)
    valid = valid & jnp.all(jnp.isfinite(e), -1)  # a NaN target is no zero error
    e = jnp.where(valid[:, None], e, 0.0)
    e2 = jnp.sum(e**2, -1)
    e2_safe = jnp.where(e2 > 0, e2, 1.0)  # double where: a NaN-free gradient of the norm at 0
    en = jnp.where(e2 > 0, jnp.sqrt(e2_safe), 0.0)
    count = jnp.maximum(jnp.sum(valid), 1)
    ms = jnp.sum(e2) / count
    rms = jnp.where(ms > 0, jnp.sqrt(jnp.where(ms > 0, ms, 1.0)), 0.0)
    peak = jnp.max(jnp.where(valid[:, None], jnp.abs(tau), 0.0))
    left = jnp.any(~valid)  # a saved state beyond this call's max_state also counts as diverged
    diverged = traj.diverged | left
    failed = diverged | ~traj.solver_ok
    nan = jnp.asarray(jnp.nan, rms.dtype)
    t_div = jnp.where(left, traj.t.astype(rms.dtype)[jnp.argmax(~valid)], nan)
    return dict(
        rms_error=jnp.where(failed, nan, rms),
        max_error=jnp.where(failed, nan, jnp.max(en)),
        final_error=jnp.where(failed, nan, en[-1]),
        peak_torque=jnp.where(failed, nan, peak),
        diverged=diverged,
        solver_ok=traj.solver_ok,
        t_diverged=t_div,
    )


def initial_state(controller: Controller, q0, qd0, func: str, name: str | None = None) -> tuple[Array, Array]:
    """`(q0, qd0)` as given, or else the controller's joint reference at `t = 0`."""
    if q0 is None:
        ref = getattr(controller, "reference", None)
        if not isinstance(ref, JointReference):
            which = "" if name is None else f" for controller {name!r}"
            raise ValueError(f"{func}: q0 must be given{which} ({type(controller).__name__} has no joint reference)")
        r = ref(0.0)
        q0 = r.q
        qd0 = r.qd if qd0 is None else qd0
    q0 = _float(q0)
    qd0 = jnp.zeros_like(q0) if qd0 is None else _float(qd0)
    for nm, x in (("q0", q0), ("qd0", qd0)):
        if x.shape != (2,):
            raise ValueError(f"{func}: {nm} must have shape (2,) (one initial state for every sample); got {x.shape}")
    return q0, qd0.astype(q0.dtype)


# --------------------------------------------------------------------------------------------
# Sharding helpers


def _global(tree, sharding: NamedSharding):
    """Every array leaf of `tree` as a global `jax.Array` with `sharding`.

    Built with `jax.make_array_from_callback`, which asks this process only for the shards its
    own devices hold: right on one device, on several, and across hosts (every process holds
    the same host values, so any shard can be cut from them). PRNG keys travel as key data.
    """

    def put(x):
        if not eqx.is_array(x):
            return x
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree)


def _mesh(devices, mesh) -> Mesh:
    if mesh is not None and devices is not None:
        raise ValueError("monte_carlo: pass devices or mesh, not both")
    if mesh is not None:
        if not isinstance(mesh, Mesh):
            raise ValueError(f"monte_carlo: mesh must be a jax.sharding.Mesh; got {type(mesh).__name__}")
        return mesh
    devs = jax.devices() if devices is None else list(devices)
    if not devs:
        raise ValueError("monte_carlo: devices must be a non-empty sequence of jax devices")
    return Mesh(np.array(devs), ("batch",))


# --------------------------------------------------------------------------------------------
# The jitted chunk


class _Static(eqx.Module):
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    save_every: int = eqx.field(static=True)
    max_state: float = eqx.field(static=True)
    replicated: NamedSharding = eqx.field(static=True)


def _chunk_impl(groups, nominal, uncertainty, bases, indices, plants, tau_max, solver, static: _Static):
    """Per-sample metrics of one chunk of draws (traced once per chunk shape).

    `groups`: `(names, controller, (q0, qd0))` per group of controllers of one structure; a
    group of several has its controllers and initial states stacked and is vmapped over them,
    so it is traced (and compiled) once, not once per controller.
    """
    drawn, noise_keys, info = jax.vmap(lambda i: _draw(nominal, uncertainty, bases, i))(indices)
    plants = drawn if plants is None else plants
    out = {"_draw": dict(payload=info.payload, resampled=info.resampled, clipped=info.clipped)}

    def run(c, q0, qd0):
        def one(p, k_noise):
            sensor = uncertainty.sensor
            if sensor is not None:
                sensor = eqx.tree_at(lambda s: s.key, sensor, k_noise)
            traj = simulate(
                p,
                c,
                q0,
                qd0,
                t1=static.t1,
                dt=static.dt,
                save_every=static.save_every,
                solver=solver,
                tau_max=tau_max,
                sensor=sensor,
                max_state=static.max_state,
            )
            return trajectory_metrics(traj, max_state=static.max_state)

        return jax.vmap(one)(plants, noise_keys)

    for names, c, (q0, qd0) in groups:
        if len(names) == 1:
            out[names[0]] = run(c, q0, qd0)
            continue
        res = jax.vmap(run)(c, q0, qd0)
        for j, name in enumerate(names):
            out[name] = jax.tree.map(lambda x, j=j: x[j], res)
    # replicate the (small) per-sample results: every process can then read all of them
    return jax.lax.with_sharding_constraint(out, static.replicated)


def _group(controllers: dict[str, Controller], starts: dict) -> tuple:
    """Controllers of one structure (pytree and leaf shapes) stacked into one group each."""
    by_kind: dict[Any, list[str]] = {}
    for name, c in controllers.items():
        leaves, treedef = jax.tree.flatten(c)
        kind = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
        by_kind.setdefault(kind, []).append(name)
    groups = []
    for names in by_kind.values():
        if len(names) == 1:
            groups.append(((names[0],), controllers[names[0]], starts[names[0]]))
            continue

        def stack(*xs):
            return jnp.stack([jnp.asarray(x) for x in xs])

        c = jax.tree.map(stack, *(controllers[k] for k in names))
        q0 = tuple(stack(*(starts[k][i] for k in names)) for i in range(2))
        groups.append((tuple(names), c, q0))
    return tuple(groups)


@eqx.filter_jit
def _run_chunk(*args):
    # `_chunk_impl` is looked up when traced, so a test can wrap it to count the traces
    return _chunk_impl(*args)


# --------------------------------------------------------------------------------------------
# Results


def quantile_name(q: float) -> str:
    """`0.05 -> "q5"`, `0.5 -> "q50"`, `0.995 -> "q99.5"`."""
    return f"q{100 * q:g}"


def summarize(
    samples: Mapping[str, np.ndarray], *, tolerance: float, quantiles: Sequence[float] = QUANTILES
) -> dict[str, Any]:
    """The summary of per-sample results (as in `MonteCarloResult.summary`).

    `success`: neither diverged nor failed in the solver, and `final_error < tolerance`; a
    diverged or failed run counts as a failure in `success_rate`. `n_diverged` and
    `n_solver_failed` count those runs, `n_failed` the runs that did either. The metric
    statistics (mean, standard deviation, min, quantiles, max) are over the runs that neither
    diverged nor failed and whose value is finite (`n` of them per metric, `metrics_n` runs
    that neither diverged nor failed); `None` where there are none. A diverged run's metrics
    are NaN ([`trajectory_metrics`][]) and never enter them.
    """
    diverged = np.asarray(samples["diverged"], bool)
    solver_ok = np.asarray(samples["solver_ok"], bool)
    n = int(diverged.size)
    ok = ~diverged & solver_ok
    final = np.asarray(samples["final_error"], np.float64)
    success = ok & np.isfinite(final) & (final < tolerance)
    stats = {}
    for m in METRICS:
        x = np.asarray(samples[m], np.float64)
        x = x[ok & np.isfinite(x)]
        if x.size == 0:
            stats[m] = {k: None for k in ("mean", "std", "min", *map(quantile_name, quantiles), "max")}
            stats[m]["n"] = 0
            continue
        qs = np.quantile(x, list(quantiles))
        stats[m] = dict(
            mean=float(x.mean()),
            std=float(x.std()),
            min=float(x.min()),
            **{quantile_name(q): float(v) for q, v in zip(quantiles, qs, strict=True)},
            max=float(x.max()),
            n=int(x.size),
        )
    out = dict(
        n=n,
        tolerance=float(tolerance),
        n_success=int(success.sum()),
        success_rate=float(success.mean()),
        n_diverged=int(diverged.sum()),
        diverged_rate=float(diverged.mean()),
        n_solver_failed=int((~solver_ok).sum()),
        n_failed=int((~ok).sum()),
        metrics_n=int(ok.sum()),
        metrics=stats,
    )
    if "t_diverged" in samples:
        td = np.asarray(samples["t_diverged"], np.float64)[diverged]
        td = td[np.isfinite(td)]
        out["t_diverged_min"] = float(td.min()) if td.size else None
    if "resampled" in samples:
        out["draws"] = dict(
            n_resampled=int(np.sum(samples["resampled"])),
            n_clipped=int(np.sum(samples["clipped"])),
            payload_mean=float(np.mean(samples["payload"])),
        )
    return out


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """The outcome of [`monte_carlo`][] for one controller.

    **Fields:**
    - `samples`: name -> `(n,)` NumPy array: the [`METRICS`][] (NaN for a run that diverged
      or whose solver failed), `diverged`, `t_diverged` (s, NaN where none), `solver_ok`,
      `success`, and for drawn plants `payload` (kg), `resampled`, `clipped`.
    - `summary`: a plain dict (see [`summarize`][]): success rate (a diverged run is a
      failure), divergence and solver-failure counts, per-metric mean, standard deviation,
      quantiles and maximum over the runs that did not fail.
    - `config`: the run's settings; `timing`: wall times (s), `first_chunk_s` including the
      compilation (when not cached from an earlier call, nor done ahead by `memory_analysis`).
    - `resources`: `per_sample_host_bytes` (the per-sample arrays of all controllers kept on
      the host), `chunk_size`, and with `memory_analysis=True` `xla_chunk_memory`, XLA's
      account of the compiled chunk in bytes.
    """

    samples: dict[str, np.ndarray]
    summary: dict[str, Any]
    config: dict[str, Any]
    timing: dict[str, Any]
    resources: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.summary["n"])

    def as_dict(self, *, samples: bool = False) -> dict[str, Any]:
        """JSON-ready (non-finite numbers become `None`); the per-sample arrays only if `samples`."""
        d = dict(summary=self.summary, config=self.config, timing=self.timing, resources=self.resources)
        if samples:
            d["samples"] = self.samples
        return _jsonable(d)


def _memory_stats(compiled) -> dict[str, int] | None:
    """XLA's memory analysis of a compiled function (bytes), where the backend provides it."""
    compiled = getattr(compiled, "compiled", compiled)  # equinox's wrapper around jax's Compiled
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "generated_code_size_in_bytes")
    return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


class _Progress:
    """A one-line progress bar over chunks, on stderr."""

    def __init__(self, total: int, n: int, enabled: bool, width: int = 30):
        self.total, self.n, self.width = total, n, width
        self.enabled = enabled and jax.process_index() == 0
        self.t0 = time.perf_counter()

    def update(self, done: int, samples: int) -> None:
        if not self.enabled:
            return
        fill = int(self.width * done / self.total)
        dt = time.perf_counter() - self.t0
        rate = f"{samples / dt:,.0f} samples/s" if dt > 0 else ""
        bar = "#" * fill + "-" * (self.width - fill)
        sys.stderr.write(f"\rmonte_carlo [{bar}] {done}/{self.total} chunks, {samples}/{self.n} samples, {rate}  ")
        if done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def monte_carlo(
    controller: Controller | Mapping[str, Controller],
    nominal: ArmParams,
    uncertainty: Uncertainty | None,
    n: int,
    key: PRNGKeyArray,
    *,
    t1: float,
    dt: float,
    q0: Float[ArrayLike, "2"] | None = None,
    qd0: Float[ArrayLike, "2"] | None = None,
    plants: ArmParams | None = None,
    chunk_size: int = 1024,
    save_every: int = 1,
    tau_max: Float[ArrayLike, "*2"] | None = None,
    tolerance: float = 1e-2,
    quantiles: Sequence[float] = QUANTILES,
    max_state: float = 1e4,
    solver=None,
    progress: bool = True,
    devices: Sequence[jax.Device] | None = None,
    mesh: Mesh | None = None,
    memory_analysis: bool = False,
) -> MonteCarloResult | dict[str, MonteCarloResult]:
    r"""Simulate `controller` on `n` plants drawn around `nominal` and summarize the outcome.

    Each run is [`simulate`][] of one drawn plant (see [`sample_plants`][]) from `(q0, qd0)`
    over `[0, t1]`, reduced to per-sample metrics by [`trajectory_metrics`][]. The runs go
    `chunk_size` at a time through one jit-compiled `vmap` (compiled once, reused for every
    chunk: the last chunk is padded, never smaller), sharded over the devices of `mesh`.
    The draws do not depend on `chunk_size`, the devices or `n` (sample `i` is the same plant
    in every run); the per-sample results are then the same up to rounding (XLA's code for a
    batch of another size may round an operation differently, and the closed loop carries the
    last bit along: measured within 1e-13 relative, most samples bit for bit).

    **Arguments:**
    - `controller`: a [`Controller`][], or a dict name -> controller: all are run on the same
      draws (in one compiled chunk) and the result is a dict with one entry per name.
      Controllers of the same structure (class and field shapes, e.g. one law with several
      gain sets) are stacked and vmapped over, so they cost one compilation, not one each.
    - `nominal`: the nominal arm; `uncertainty`: an [`Uncertainty`][] (`None`: none).
    - `n`: number of samples (>= 1); `key`: PRNG key of the draws.
    - `t1`, `dt`, `save_every`, `tau_max`, `max_state`, `solver`: as for [`simulate`][]. The
      metrics are taken at the saved times (every `save_every` steps; default every step).
      Memory per chunk is about `chunk_size * t1 / (dt * save_every)` saved states (some
      100 bytes each in float64).
    - `q0, qd0`: the initial state, shape `(2,)`; default the controller's joint reference at
      `t = 0` (per controller), with zero velocity if it has no reference velocity.
    - `plants`: run these plants (an `ArmParams` batch of shape `(n,)`) instead of drawing
      them; `uncertainty` then only contributes its sensor.
    - `chunk_size`: samples per compiled batch (rounded up to a multiple of the device count).
    - `tolerance`: a run succeeds if it neither diverged nor failed and `final_error < tolerance`.
    - `quantiles`: of the summary, default 5, 50, 95 and 99 %.
    - `progress`: a progress bar over the chunks on stderr.
    - `devices` (default `jax.devices()`) or `mesh` (a `jax.sharding.Mesh`; the batch is
      sharded over all its axes): where the chunks run. For several hosts, call
      `jax.distributed.initialize()` on each, then this same call on each.
    - `memory_analysis`: compile the chunk ahead of the run (JAX reuses that compilation for
      the run) and report XLA's memory analysis of it (argument, output and temporary bytes,
      per device) in `result.resources`, to size `chunk_size`; the compilation time is then
      `timing["compile_s"]`, apart from the run's.

    **Returns:** a [`MonteCarloResult`][], or a dict of them for a dict of controllers.
    A diverging sample is flagged in `samples["diverged"]` (with `samples["t_diverged"]`), its
    metrics are NaN, and it leaves the others untouched.
    """
    func = "monte_carlo"
    single = not isinstance(controller, Mapping)
    controllers = {"controller": controller} if single else dict(controller)
    if not controllers:
        raise ValueError(f"{func}: controller must be a Controller or a non-empty dict of them")
    for name, c in controllers.items():
        if not isinstance(name, str):
            raise ValueError(f"{func}: controller names must be strings; got {name!r}")
        if not isinstance(c, Controller):
            raise ValueError(f"{func}: controller {name!r} must be a scarajax Controller; got {type(c).__name__}")
    _check_nominal(nominal, func)
    uncertainty = Uncertainty() if uncertainty is None else uncertainty
    if not isinstance(uncertainty, Uncertainty):
        raise ValueError(f"{func}: uncertainty must be an Uncertainty or None; got {type(uncertainty).__name__}")
    n = _check_count(n, "n", func)
    if n >= np.iinfo(np.int32).max:
        raise ValueError(f"{func}: n must be below 2**31; got n={n}")
    _check_key(key, func)
    chunk_size = _check_count(chunk_size, "chunk_size", func)
    save_every = _check_count(save_every, "save_every", func)
    if not (isinstance(tolerance, (int, float, np.floating)) and tolerance > 0):
        raise ValueError(f"{func}: tolerance must be a positive number; got tolerance={tolerance!r}")
    quantiles = tuple(float(q) for q in quantiles)
    if not all(0 <= q <= 1 for q in quantiles):
        raise ValueError(f"{func}: quantiles must lie in [0, 1]; got {quantiles}")
    if plants is not None:
        if not isinstance(plants, ArmParams) or plants.batch_shape != (n,):
            shape = getattr(plants, "batch_shape", type(plants).__name__)
            raise ValueError(f"{func}: plants must be an ArmParams batch of shape (n,) = ({n},); got {shape}")
    starts = {name: initial_state(c, q0, qd0, func, None if single else name) for name, c in controllers.items()}
    horizon(t1, dt, save_every, func)  # before any compilation

    mesh = _mesh(devices, mesh)
    axes = tuple(mesh.axis_names)
    batch = NamedSharding(mesh, PartitionSpec(axes))
    replicated = NamedSharding(mesh, PartitionSpec())
    n_dev = mesh.size
    c = -(-min(chunk_size, n) // n_dev) * n_dev  # the chunk: padded to a multiple of the devices
    n_chunks = -(-n // c)
    static = _Static(
        t1=float(t1), dt=float(dt), save_every=save_every, max_state=float(max_state), replicated=replicated
    )
    groups = _group(controllers, starts)
    shared = _global((groups, nominal, uncertainty, _base_keys(key), tau_max, solver), replicated)
    g_groups, g_nominal, g_unc, g_key, g_tau_max, g_solver = shared
    host_plants = None if plants is None else jax.tree.map(np.asarray, plants)

    out: dict[str, dict[str, np.ndarray]] = {}
    bar = _Progress(n_chunks, n, progress)
    t_start = time.perf_counter()
    first_chunk_s = None

    def inputs(k):
        lo = k * c
        idx = np.arange(lo, lo + c, dtype=np.int32)
        chunk_plants = None
        if host_plants is not None:  # pad the last chunk by repeating its last plant
            take = np.minimum(idx, n - 1)
            chunk_plants = _global(jax.tree.map(lambda x: x[take], host_plants), batch)
        return _global(idx, batch), chunk_plants

    def collect(k, res):
        lo = k * c
        m = min(c, n - lo)
        res = jax.tree.map(np.asarray, res)
        for group, values in res.items():
            dest = out.setdefault(group, {})
            for name, v in values.items():
                if name not in dest:
                    dest[name] = np.empty((n,), v.dtype)
                dest[name][lo : lo + m] = v[:m]

    xla_memory = compile_s = None
    if memory_analysis:  # compiled ahead of the run, for XLA's account of the chunk's memory
        idx0, plants0 = inputs(0)
        lowered = _run_chunk.lower(g_groups, g_nominal, g_unc, g_key, idx0, plants0, g_tau_max, g_solver, static)
        xla_memory = _memory_stats(lowered.compile())
        compile_s = time.perf_counter() - t_start
        t_start = time.perf_counter()

    pending = None
    for k in range(n_chunks):
        idx, chunk_plants = inputs(k)
        res = _run_chunk(g_groups, g_nominal, g_unc, g_key, idx, chunk_plants, g_tau_max, g_solver, static)
        if pending is not None:  # fetch the previous chunk while this one runs
            collect(*pending)
            bar.update(pending[0] + 1, min((pending[0] + 1) * c, n))
        if first_chunk_s is None:
            jax.block_until_ready(res)
            first_chunk_s = time.perf_counter() - t_start
        pending = (k, res)
    collect(*pending)
    bar.update(n_chunks, n)
    total_s = time.perf_counter() - t_start

    draws = out.pop("_draw")
    config = dict(
        n=n,
        t1=float(t1),
        dt=float(dt),
        save_every=save_every,
        tau_max=None if tau_max is None else np.asarray(tau_max).tolist(),
        q0=None,
        qd0=None,
        tolerance=float(tolerance),
        chunk_size=c,
        n_chunks=n_chunks,
        devices=n_dev,
        processes=jax.process_count(),
        plants="given" if plants is not None else "drawn",
        uncertainty=uncertainty.as_dict(),
        dtype=str(nominal.m2.dtype),
    )
    timing = dict(total_s=total_s, first_chunk_s=first_chunk_s, samples_per_s=n / total_s)
    if compile_s is not None:
        timing["compile_s"] = compile_s
    host_bytes = sum(v.nbytes for group in out.values() for v in group.values()) + sum(v.nbytes for v in draws.values())
    resources = dict(xla_chunk_memory=xla_memory, per_sample_host_bytes=host_bytes, chunk_size=c)
    results = {}
    for name in controllers:
        s = dict(out[name])
        if plants is None:
            s.update(draws)
        s["success"] = ~s["diverged"] & s["solver_ok"] & (np.nan_to_num(s["final_error"], nan=np.inf) < tolerance)
        cfg = dict(config, controller=type(controllers[name]).__name__)
        cfg["q0"], cfg["qd0"] = (np.asarray(x).tolist() for x in starts[name])
        results[name] = MonteCarloResult(
            samples=s,
            summary=summarize(s, tolerance=tolerance, quantiles=quantiles),
            config=cfg,
            timing=timing,
            resources=resources,
        )
    return results["controller"] if single else results


__all__ = [
    "METRICS",
    "QUANTILES",
    "UNCERTAIN_FIELDS",
    "MonteCarloResult",
    "Uncertainty",
    "initial_state",
    "monte_carlo",
    "quantile_name",
    "sample_plants",
    "summarize",
    "trajectory_metrics",
    "with_payload",
]
