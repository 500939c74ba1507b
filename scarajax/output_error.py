r"""Output-error identification: the multiple-shooting fit of the base parameters to the
measured angles, simulating the logged torque through the model (structured
Levenberg-Marquardt, with a Kalman whitener for torque noise entering as an input
disturbance), and its uncertainty.

[`identify`][scarajax.identification.identify] and
[`fit_output_error`][scarajax.identification.fit_output_error] call [`output_error_fit`][] and
judge its result; this module holds the numerics only. See the identification module's
docstring for the method and its standard errors.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .diagnostics import floor_variance
from .dynamics import forward_dynamics
from .params import consistent_from_theta, theta_from_consistent


def minimize(loss, x0, optimizer, steps: int):
    """Run an optax optimizer for `steps` iterations in one `lax.scan`; returns (x, losses).

    Line-search optimizers (L-BFGS) get the value and the objective through optax's extra
    arguments and reuse the value and gradient they stored; others simply ignore them.
    """
    optimizer = optax.with_extra_args_support(optimizer)
    state0 = optimizer.init(x0)
    if optax.tree_utils.tree_get_all_with_path(state0, "value"):
        value_and_grad = optax.value_and_grad_from_state(loss)
    else:
        plain = jax.value_and_grad(loss)
        value_and_grad = lambda x, state: plain(x)  # noqa: E731

    def step(carry, _):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = optimizer.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(x, updates), state), value

    (x, _), losses = jax.lax.scan(step, (x0, state0), None, length=steps)
    return x, losses


def _savgol_smoothing_weights(window: int, order: int) -> np.ndarray:
    """Centre-row Savitzky-Golay smoothing weights (NumPy, for shapes fixed at trace time)."""
    h = window // 2
    u = (np.arange(window) - h) / max(h, 1)
    A = u[:, None] ** np.arange(order + 1)
    return (A @ np.linalg.pinv(A))[h]


def _rk4_step(a, q, v, u0, u1, dt, torque_hold):
    """One sample interval: `_substeps(dt)` classical RK4 steps, the torque held (`"zoh"`) or
    interpolated linearly from `u0` to `u1` (`"sample"`). Several substeps keep a coarse log
    (100 Hz) from adding the integrator's error to the fit."""
    k = _substeps(dt)
    h = dt / k

    def substep(i, state):
        q, v = state
        if torque_hold == "zoh":
            ua = um = ue = u0
        else:
            ua, um, ue = (u0 + (u1 - u0) * (i + c) / k for c in (0.0, 0.5, 1.0))
        a1 = forward_dynamics(a, q, v, ua)
        v2 = v + 0.5 * h * a1
        a2 = forward_dynamics(a, q + 0.5 * h * v, v2, um)
        v3 = v + 0.5 * h * a2
        a3 = forward_dynamics(a, q + 0.5 * h * v2, v3, um)
        v4 = v + h * a3
        a4 = forward_dynamics(a, q + h * v3, v4, ue)
        return q + h / 6 * (v + 2 * v2 + 2 * v3 + v4), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)

    if k == 1:
        return substep(0, (q, v))
    return jax.lax.fori_loop(0, k, substep, (q, v))


OE_SEGMENT_SECONDS = 0.2  # output error's default shooting-segment length


def default_segment(dt: float) -> int:
    """Samples per output-error segment by default: 0.2 s worth, at least 20."""
    return max(20, int(round(OE_SEGMENT_SECONDS / float(dt))))


OE_MAX_STEP = 1e-3  # s: output error's integration step at most (substeps per sample interval)


def _substeps(dt: float) -> int:
    return max(1, int(np.ceil(float(dt) / OE_MAX_STEP - 1e-9)))


def output_error_fit(
    ds, a_start, *, dt, window, order, optimizer, steps, segment, torque_hold, physical, residual_model, qd_log=None
) -> dict:
    """Multiple-shooting output error; pure (jit / vmap). Returns a dict of arrays."""
    from .filtering import differentiate

    q_meas = jnp.asarray(ds.q)
    tau = jnp.asarray(ds.tau)
    dtype = q_meas.dtype
    n = q_meas.shape[0]
    L = int(min(segment, n))
    if L < 3:
        raise ValueError(f"identify: segment must be at least 3 samples; got {segment}")
    S = n // L
    used = S * L
    q_s, qd_f, qdd_f = differentiate(ds.t, q_meas, window=window, order=order, uniform_rtol=1e-3)
    qd_init = qd_f if qd_log is None else jnp.asarray(qd_log)
    qs = q_meas[:used].reshape(S, L, 2)
    taus = tau[:used].reshape(S, L, 2)
    tau_next = jnp.concatenate([tau[1 : used + 1], tau[used - 1 : used]])[:used].reshape(S, L, 2)
    a_scale = jnp.where(jnp.abs(a_start) > 0, jnp.abs(a_start), 1.0)
    v_scale = jnp.maximum(jnp.std(qd_init, axis=0), 1e-3)
    z0 = jnp.concatenate([q_s[:used:L], qd_init[:used:L] / v_scale], axis=1)  # (S, 4) segment initial states
    x0a = theta_from_consistent(a_start) if physical else a_start / a_scale

    def to_a(xa):
        return consistent_from_theta(xa) if physical else xa * a_scale

    def segment_residual(xa, z, tau_s, tau_next_s, q_s):
        a = to_a(xa)

        def step(state, u):
            qq, vv = state
            return _rk4_step(a, qq, vv, u[0], u[1], dt, torque_hold), qq

        _, qsim = jax.lax.scan(step, (z[:2], z[2:] * v_scale), (tau_s, tau_next_s))
        return qsim - q_s  # (L, 2): the angle at each sample, before its interval

    def residuals(xa, z):
        return jax.vmap(segment_residual, in_axes=(None, 0, 0, 0, 0))(xa, z, taus, tau_next, qs)

    def linearize(xa, z):
        def one(zs, tau_s, tau_next_s, q_s):
            f = lambda xa, zs: (segment_residual(xa, zs, tau_s, tau_next_s, q_s),) * 2  # noqa: E731
            (Ja, Jz), r = jax.jacfwd(f, argnums=(0, 1), has_aux=True)(xa, zs)
            return r, Ja, Jz

        return jax.vmap(one)(z, taus, tau_next, qs)  # (S, L, 2), (S, L, 2, 7), (S, L, 2, 4)

    if residual_model == "input_noise":
        h = window // 2
        # the white part of the logged torque, its sensor noise, from the second differences
        # (E (e_{k+1} - 2 e_k + e_{k-1})^2 = 6 s_e^2; a smooth torque adds next to nothing)
        s_e2 = floor_variance(jnp.mean((tau[2:] - 2 * tau[1:-1] + tau[:-2]) ** 2, axis=0) / 6)
        # the angle noise: what the smoothing filter removes, E (q - smooth q)^2 = (1 - c0) s_q^2
        c0 = _savgol_smoothing_weights(window, order)[h]
        s_q2 = floor_variance(jnp.mean((q_meas - q_s)[h : n - h] ** 2, axis=0) / (1 - c0))
        kalman = _kalman_whitener(_segment_linearization_fn(to_a, dt, torque_hold, v_scale), s_e2, s_q2, dtype)

    def white_of(xa, z, r):
        """Per-joint weights from the residual (white angle noise)."""
        w = 1.0 / jnp.sqrt(floor_variance(jnp.mean(r**2, axis=(0, 1))))

        def apply(X):
            return X * w.reshape((1, 1, 2) + (1,) * (X.ndim - 3))

        return apply

    def kalman_of(xa, z):
        return kalman(jax.lax.stop_gradient(xa), jax.lax.stop_gradient(z), taus, tau_next)

    def normal_equations(r, Ja, Jz, white):
        X = white(jnp.concatenate([r[..., None], Ja, Jz], axis=-1))  # one pass for all 12 columns
        rw, Jaw, Jzw = X[..., 0], X[..., 1:8], X[..., 8:]
        Haa = jnp.einsum("slji,sljk->ik", Jaw, Jaw)
        Haz = jnp.einsum("slji,sljk->sik", Jaw, Jzw)
        Hzz = jnp.einsum("slji,sljk->sik", Jzw, Jzw)
        ga = jnp.einsum("slji,slj->si", Jaw, rw)  # per segment
        gz = jnp.einsum("slji,slj->si", Jzw, rw)
        return (Haa, Haz, Hzz, ga, gz), jnp.sum(rw**2)

    def eliminate(Haa, Haz, Hzz, ga, gz):
        """Schur complement on the parameters after eliminating every segment's state."""
        X = jnp.linalg.solve(Hzz, jnp.concatenate([jnp.swapaxes(Haz, 1, 2), gz[..., None]], axis=2))
        Sc = Haa - jnp.einsum("sik,skj->ij", Haz, X[..., :7])
        g_seg = ga - jnp.einsum("sik,sk->si", Haz, X[..., 7])
        return Sc, g_seg, X

    def lm_step(H, lam, b):
        Haa, Haz, Hzz, ga, gz = H
        eye4, eye7 = jnp.eye(4, dtype=dtype), jnp.eye(7, dtype=dtype)
        dz_ = jnp.diagonal(Hzz, axis1=1, axis2=2)
        Hzz_d = Hzz + lam * (dz_ + 1e-12 * jnp.max(dz_, axis=1, keepdims=True))[:, :, None] * eye4
        Haa_d = Haa + lam * (jnp.diag(Haa) + 1e-12 * jnp.max(jnp.diag(Haa))) * eye7
        Sc, g_seg, X = eliminate(Haa_d, Haz, Hzz_d, ga, gz)
        da = -jnp.linalg.solve(Sc, g_seg.sum(axis=0) - b)
        dz = -(X[..., 7] + jnp.einsum("skj,j->sk", X[..., :7], da))
        return da, dz

    def lm(xa, z, white_fixed, b, n_steps):
        """Levenberg-Marquardt (Marquardt's diagonal scaling) on the score equation
        J^T W^T W r = b; `white_fixed=None`: per-joint weights re-estimated at each iteration."""

        def iteration(carry, _):
            xa, z, lam = carry
            r, Ja, Jz = linearize(xa, z)
            white = white_of(xa, z, r) if white_fixed is None else white_fixed
            H, loss = normal_equations(r, Ja, Jz, white)
            da, dz = lm_step(H, lam, b)
            # accept when the objective whose stationary point solves the score equation decreases
            loss_new = jnp.sum(white(residuals(xa + da, z + dz)) ** 2) - 2 * b @ da
            ok = jnp.isfinite(loss_new) & (loss_new < loss)
            xa, z = jnp.where(ok, xa + da, xa), jnp.where(ok, z + dz, z)
            lam = jnp.clip(jnp.where(ok, lam / 3, lam * 4), 1e-12, 1e12)
            return (xa, z, lam), (jnp.sqrt(jnp.mean(r**2, axis=(0, 1))), ok)

        (xa, z, _), (rms, ok) = jax.lax.scan(iteration, (xa, z, jnp.asarray(1e-3, dtype)), None, length=n_steps)
        return xa, z, rms, ok

    def first_order(xa, z, white, b, n_steps):
        """An optax optimizer on the same objective, whitening fixed."""

        def loss(x):
            return (jnp.sum(white(residuals(x["a"], x["z"])) ** 2) - 2 * b @ (x["a"] - xa)) / r0.size

        x, losses = minimize(loss, dict(a=xa, z=z), optimizer, n_steps)
        rms = jnp.broadcast_to(jnp.sqrt(jnp.abs(losses))[:, None], (n_steps, 2))
        return x["a"], x["z"], rms, jnp.ones(n_steps, bool)

    r0 = residuals(x0a, z0)
    zero = jnp.zeros(7, dtype)
    if residual_model == "white":
        if optimizer is None:
            xa, z, rms_history, accepted = lm(x0a, z0, None, zero, steps)
        else:
            xa, z, rms_history, accepted = first_order(x0a, z0, white_of(x0a, z0, r0), zero, steps)
        b = zero
    else:
        # two phases: the white model (robust from a poor start), then, from its estimate, the
        # input-noise whitening along that simulation with the errors-in-variables correction
        n1 = steps - steps // 2
        if optimizer is None:
            xa, z, rms1, ok1 = lm(x0a, z0, None, zero, n1)
        else:
            xa, z, rms1, ok1 = first_order(x0a, z0, white_of(x0a, z0, r0), zero, n1)
        _, _, Jz1 = linearize(xa, z)
        white1 = kalman_of(xa, z)
        b = _noise_score(
            segment_residual, white1, jax.lax.stop_gradient(xa), jax.lax.stop_gradient(z), Jz1, taus, tau_next, qs, s_e2
        )
        solve = lm if optimizer is None else first_order
        xa1, z1 = xa, z
        xa, z, rms2, ok2 = solve(xa, z, white1, b, steps - n1)
        rms_history, accepted = jnp.concatenate([rms1, rms2]), jnp.concatenate([ok1, ok2])

    def uncertainty(xa, z, white, b):
        """Schur complement of the undamped normal equations at the estimate; segments as
        independent clusters (sandwich); too few segments for a 7x7 estimate: Gauss-Newton."""
        r, Ja, Jz = linearize(xa, z)
        (Haa, Haz, Hzz, ga, gz), wss = normal_equations(r, Ja, Jz, white)
        Sc, g_seg, _ = eliminate(Haa, Haz, Hzz, ga, gz)
        Sc_inv = jnp.linalg.inv(Sc)
        cov_gn = wss / max(r.size - 7 - 4 * S, 1) * Sc_inv
        g_c = g_seg - b / S
        # the jackknife (CR3) correction of the cluster sandwich: each segment's score is taken
        # as if its own data were left out of the fit, g_s <- (I - Sc_s Sc^-1)^-1 g_s, with
        # Sc_s its block of the Schur complement (a fit with a few dozen segments otherwise
        # leaves their scores too small: the standard errors came out 10-20 % low)
        Jaw = white(Ja)  # the whitening acts column by column
        Haa_s = jnp.einsum("slji,sljk->sik", Jaw, Jaw)
        Sc_s = Haa_s - jnp.einsum("sik,skj->sij", Haz, jnp.linalg.solve(Hzz, jnp.swapaxes(Haz, 1, 2)))
        lev = jnp.eye(7, dtype=dtype)[None] - jnp.einsum("sij,jk->sik", Sc_s, Sc_inv)
        g_c = jnp.linalg.solve(lev, g_c[..., None])[..., 0]
        meat = g_c.T @ g_c * ((S - 1) / S)
        cov_x = Sc_inv @ meat @ Sc_inv if S >= 15 else cov_gn
        Jt = jax.jacfwd(to_a)(xa)
        return dict(
            cov=Jt @ cov_x @ Jt.T,
            cov_gn=Jt @ cov_gn @ Jt.T,
            rms=jnp.sqrt(jnp.mean(r**2, axis=(0, 1))),
            wrms=jnp.sqrt(wss / max(r.size - 7 - 4 * S, 1)),
        )

    if residual_model == "white":
        u = uncertainty(xa, z, white_of(xa, z, residuals(xa, z)), b)
        kept = jnp.asarray(True)
    else:
        # a guard: the input-noise phase corrects a bias of some tenths of a per cent; when it
        # moves the simulation away from the log instead (a torque-noise estimate inflated by
        # real, unlogged torque chatter), the white-model estimate of phase 1 is kept
        u2 = uncertainty(xa, z, white1, b)
        u1 = uncertainty(xa1, z1, white_of(xa1, z1, residuals(xa1, z1)), zero)
        kept = jnp.all(u2["rms"] <= _INPUT_NOISE_GUARD * u1["rms"]) & jnp.all(jnp.isfinite(u2["cov"]))
        u = jax.tree.map(lambda x2, x1: jnp.where(kept, x2, x1), u2, u1)
        xa, z, b = jnp.where(kept, xa, xa1), jnp.where(kept, z, z1), jnp.where(kept, b, zero)
    cov = u["cov"]
    return dict(
        a=to_a(xa),
        cov=cov,
        std=jnp.sqrt(jnp.diag(cov)),
        std_gauss_newton=jnp.sqrt(jnp.diag(u["cov_gn"])),
        residual_rms=u["rms"],
        rms_history=rms_history,
        accepted=accepted,
        noise_bias=b,
        whitened_rms=u["wrms"],
        input_noise_kept=kept,
    )


_INPUT_NOISE_GUARD = 1.25  # the input-noise fit may leave at most this much more angle residual


output_error_fit_jit = eqx.filter_jit(output_error_fit)  # compiled once per log shape and settings


def _segment_linearization_fn(to_a, dt, torque_hold, v_scale):
    """`(xa, z, tau_s, tau_next_s) -> (F (L, 4, 4), B (L, 4, 2))`: the state transition and
    torque-input Jacobians of each sample interval along one segment's simulation."""

    def linearization(xa, zs, tau_s, tau_next_s):
        a = to_a(xa)

        def step(state, u):
            def f(x, du):
                return jnp.concatenate(_rk4_step(a, x[:2], x[2:], u[0] + du, u[1] + du, dt, torque_hold))

            F, B = jax.jacfwd(f, argnums=(0, 1))(jnp.concatenate(state), jnp.zeros(2, zs.dtype))
            return _rk4_step(a, state[0], state[1], u[0], u[1], dt, torque_hold), (F, B)

        _, (F, B) = jax.lax.scan(step, (zs[:2], zs[2:] * v_scale), (tau_s, tau_next_s))
        return F, B

    return linearization


def _kalman_whitener(linearization, s_e2, s_q2, dtype):
    r"""The whitening of a segment's angle residual when the logged torque carries white noise
    $e$ (per joint variance `s_e2`) and the angles white noise (`s_q2`).

    The noise in the torque drives the simulation: its deviation follows
    $\delta x_{l+1} = F_l\,\delta x_l + B_l e_l$ ($\delta x_0 = 0$: the segment's initial state
    is a parameter), and the residual is $r_l = [I\ 0]\,\delta x_l + n_l$. A Kalman filter on
    this error system turns the residual into its innovations; scaled by the inverse Cholesky
    factor of their covariance they are white with unit variance, which is $W r$ with
    $W^TW = \Sigma^{-1}$, the exact (first-order) residual covariance. The same linear filter
    applies to each Jacobian column.
    """
    R = jnp.diag(s_q2)

    def gains(F, B):
        Qn = jnp.einsum("lij,j,lkj->lik", B, s_e2, B)

        def step(P, inp):
            F_l, Q_l = inp
            S_l = P[:2, :2] + R
            K = jnp.linalg.solve(S_l, P[:2, :]).T  # P H^T S^-1, (4, 2)
            W_l = jnp.linalg.inv(jnp.linalg.cholesky(S_l))
            P = F_l @ (P - K @ P[:2, :]) @ F_l.T + Q_l
            return 0.5 * (P + P.T), (K, W_l)

        return jax.lax.scan(step, jnp.zeros((4, 4), dtype), (F, Qn))[1]

    def whitener(xa, z, taus, tau_next):
        F, B = jax.vmap(linearization, in_axes=(None, 0, 0, 0))(xa, z, taus, tau_next)
        K, W = jax.vmap(gains)(F, B)

        def filt(K_s, W_s, F_s, X):  # X (L, 2, c)
            def step(xh, inp):
                K_l, W_l, F_l, X_l = inp
                nu = X_l - xh[:2]
                return F_l @ (xh + K_l @ nu), W_l @ nu

            return jax.lax.scan(step, jnp.zeros((4, X.shape[-1]), dtype), (K_s, W_s, F_s, X))[1]

        def apply(X):  # (S, L, 2, ...) -> whitened, same shape
            Xc = X.reshape(X.shape[:3] + (-1,))
            return jax.vmap(filt)(K, W, F, Xc).reshape(X.shape)

        return apply

    return whitener


_NOISE_PROBES = 4


def _noise_score(segment_residual, white, xa, z, Jz, taus, tau_next, qs, s_e2):
    r"""$E[\tilde g]$ at the true parameters: the mean of the profiled score that the torque
    noise alone produces (the errors-in-variables bias of output error), by Monte Carlo.

    With the noise $e$ in the logged torque, the residual holds $G e$ ($G$ the response of the
    simulated angles to the torque) and the Jacobian $\partial (G e) / \partial a$, which are
    correlated, so $E[J^T W^T W r] \neq 0$ at the truth: output error is biased (towards
    larger inertia, which damps the response to the noise). Here $G e$ and its parameter
    Jacobian are computed exactly by forward-mode differentiation for a few draws of $e$ (fixed
    draws: deterministic, the same for every log); the estimate then solves
    $\tilde g(a) = E[\tilde g]$ instead of $\tilde g(a) = 0$.
    """
    Jzw = white(Jz)
    Hzz = jnp.einsum("slji,sljk->sik", Jzw, Jzw)
    keys = jax.random.split(jax.random.key(0), _NOISE_PROBES)

    def probe(key):
        e = jax.random.normal(key, taus.shape, taus.dtype) * jnp.sqrt(s_e2)
        e_next = jnp.concatenate([e.reshape(-1, 2)[1:], e.reshape(-1, 2)[-1:]]).reshape(e.shape)

        def one(zs, tau_s, tau_next_s, q_s, e_s, en_s):
            def noise_response(xa):
                Ge = jax.jvp(lambda ts, tn: segment_residual(xa, zs, ts, tn, q_s), (tau_s, tau_next_s), (e_s, en_s))[1]
                return Ge, Ge

            Je, Ge = jax.jacfwd(noise_response, has_aux=True)(xa)
            return Ge, Je

        Ge, Je = jax.vmap(one)(z, taus, tau_next, qs, e, e_next)
        X = white(jnp.concatenate([Ge[..., None], Je], axis=-1))
        rw, Jew = X[..., 0], X[..., 1:]
        a_part = jnp.einsum("slji,slj->si", Jew, rw)
        cross = jnp.einsum("slji,sljk->sik", Jew, Jzw)
        gz = jnp.einsum("slji,slj->si", Jzw, rw)
        return jnp.sum(a_part - jnp.einsum("sik,sk->si", cross, jnp.linalg.solve(Hzz, gz[..., None])[..., 0]), axis=0)

    return jnp.mean(jax.lax.map(probe, keys), axis=0)
