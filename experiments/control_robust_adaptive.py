"""Robust and adaptive control under model error on a periodic reference: sliding mode (pure
sgn with fixed steps vs a boundary layer), Slotine-Li adaptive control and the self-tuning
(RLS + computed torque) controller.

    python experiments/control_robust_adaptive.py [--quick] [--out DIR]

Sliding mode uses a_hat = 0.8 a; the adaptive and self-tuning controllers start from
a_hat0 = 0.5 a. All runs start 0.05 rad off the reference in each joint. For Slotine-Li the
Lyapunov function V = 1/2 (s^T M s + a_tilde^T Gamma^-1 a_tilde) is evaluated along the run
and its numerical derivative compared with the closed form Vdot = -s^T K_D s; also shown: a
non-adaptive computed-torque baseline with the same wrong model (a_hat = 0.5 a). All runs share
one compiled simulation (a `Bundle` of the controllers).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import (
    Bundle,
    cli,
    draw_arm,
    error_norm,
    lyapunov_check,
    out_dir,
    periodic_reference,
    tracking_metrics,
    write_json,
)  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.control import adaptive_V, adaptive_Vdot  # noqa: E402

E0 = np.array([0.05, -0.05])
LAMBDA = np.array([10.0, 10.0])
SM_K = np.array([15.0, 5.0])  # N m
SM_PHIS = (0.0, 0.01, 0.05)  # boundary layers (rad/s); 0 = pure sgn
AD_KD = np.array([20.0, 5.0])
AD_GAMMA = np.array([0.5, 2.0, 0.5, 5.0, 5.0, 200.0, 50.0])
ST_OMEGA, ST_P0, ST_LAMBDA_F = 10.0, 100.0, 20.0
LATE_S = 2.0  # the "late" window: the last 2 s of a run


def _time_within(t, ratio, tol=0.01) -> float:
    """First time after which every |a_hat_i / a_i - 1| stays below tol (inf if never)."""
    bad = np.any(np.abs(ratio - 1) >= tol, axis=1)
    if bad[-1]:
        return float("inf")
    return float(t[np.nonzero(bad)[0].max() + 1]) if bad.any() else 0.0


def main(quick: bool = False, out: str | None = None) -> dict:
    p = sj.default_arm()
    a = sj.base_parameters(p)
    a_np = np.asarray(a)
    path = out_dir("control_robust_adaptive", out)
    t1, dt = (3.0, 1e-3) if quick else (10.0, 1e-3)
    ref = periodic_reference()
    r0 = ref(0.0)
    q0, qd0 = r0.q + jnp.asarray(E0), r0.qd

    Kp, Kd = sj.ComputedTorque.critically_damped(ST_OMEGA)
    ad = sj.Adaptive(ref, 0.5 * a, Lambda=LAMBDA, K_D=AD_KD, Gamma=AD_GAMMA)
    st = sj.SelfTuning(ref, 0.5 * a, Kp=Kp, Kd=Kd, P0=ST_P0, filter_bandwidth=ST_LAMBDA_F)
    ct = sj.ComputedTorque(ref, 0.5 * a, Kp=Kp, Kd=Kd)  # the non-adaptive baseline, same wrong model

    def sliding(phi):
        return sj.SlidingMode(ref, 0.8 * a, Lambda=LAMBDA, K=SM_K, boundary_layer=phi)

    @eqx.filter_jit
    def simulate(bundle):
        """The run (saved at every step) and its tip path, in one compiled function."""
        tr = sj.simulate(p, bundle, q0, qd0, t1=t1, dt=dt)
        return tr, jax.vmap(lambda q: sj.forward_kinematics(p, q))(tr.q)

    def run(index, phi=0.0):
        """Member `index` of (sliding mode with boundary layer phi, adaptive, self-tuning, CT)."""
        tr, tip = jax.tree.map(np.asarray, simulate(Bundle((sliding(phi), ad, st, ct), jnp.asarray(index))))
        return eqx.tree_at(lambda tr: tr.z, tr, tr.z[index]), tip

    @eqx.filter_jit
    def lyapunov(ctrl, tr: sj.Trajectory):
        V = jax.vmap(lambda t, q, qd, z: adaptive_V(p, ctrl, t, q, qd, z))(tr.t, tr.q, tr.qd, tr.z)
        Vdot = jax.vmap(lambda t, q, qd, z: adaptive_Vdot(p, ctrl, t, q, qd, z))(tr.t, tr.q, tr.qd, tr.z)
        return V, Vdot

    @jax.jit
    def layer_rates(qs, k_over_phi):
        """Largest eigenvalue of M(q)^-1 diag(k/phi) = that of the symmetric D^1/2 M^-1 D^1/2."""
        d = jnp.sqrt(k_over_phi)

        def one(q):
            return jnp.linalg.eigvalsh(d[:, None] * jnp.linalg.inv(sj.mass_matrix(p, q)) * d[None, :])[-1]

        return jax.vmap(one)(qs)

    t_ref = jnp.arange(int(round(t1 / dt)) + 1) * dt
    q_ref = jax.jit(jax.vmap(lambda s: ref(s).q))(t_ref)
    tip_ref = np.asarray(jax.jit(jax.vmap(lambda q: sj.forward_kinematics(p, q)))(q_ref))
    tips = {}

    rows = {}

    # ---- 1. sliding mode: sgn vs boundary layer, saved at every step to see the chattering
    sm = {}
    for phi in SM_PHIS:
        name = "sliding mode, sgn" if phi == 0 else f"sliding mode, boundary layer {phi}"
        tr, tips[name] = run(0, phi)
        tau, s = np.asarray(tr.tau), np.asarray(tr.info["s"])
        late = np.asarray(tr.t) >= t1 - LATE_S
        sm[name] = tr
        # inside the layer tau ~ -(K / phi) s and M s_dot ~ tau: the layer's rate is the largest
        # eigenvalue of M^-1 K / phi, against RK4's stability limit 2.785 / dt on the real axis
        rates = np.asarray(layer_rates(tr.q, SM_K / phi)) if phi > 0 else np.array([np.inf])
        rows[name] = dict(
            **tracking_metrics(tr, late_s=LATE_S),
            layer_rate_max_per_s=float(rates.max()),
            layer_rate_median_per_s=float(np.median(rates)),
            rk4_limit_per_s=2.785 / dt,
            tau_total_variation_per_s=(np.abs(np.diff(tau, axis=0)).sum(axis=0) / t1).tolist(),
            s_sign_changes_per_s=[float(np.count_nonzero(np.diff(np.sign(s[:, j]))) / t1) for j in range(2)],
            max_abs_s_last_2s=np.abs(s[late]).max(axis=0).tolist(),
        )

    # ---- 2. Slotine-Li adaptive, with V along the run
    tr_ad, tips["Slotine-Li adaptive"] = run(1)
    V, Vdot = (np.asarray(v) for v in lyapunov(ad, tr_ad))  # saved at every step: V'(t) numerically
    t_ad = np.asarray(tr_ad.t)
    lyap, Vdot_num = lyapunov_check(t_ad, V, Vdot)
    ratio_ad = np.asarray(tr_ad.z) / a_np
    rows["Slotine-Li adaptive"] = dict(
        **tracking_metrics(tr_ad, late_s=LATE_S), **lyap, a_hat_over_a_final=ratio_ad[-1].tolist()
    )

    # ---- 3. self-tuning: RLS on the filtered regressor + computed torque
    tr_st, _ = run(2)
    ratio_st = np.asarray(tr_st.info["a_hat"]) / a_np
    t_st = np.asarray(tr_st.t)
    i5 = min(int(round(5.0 / dt)), len(t_st) - 1)
    en_st = error_norm(tr_st)
    consistent = np.asarray(
        jax.jit(jax.vmap(lambda x: sj.is_physically_consistent(x, require_friction=False)))(tr_st.info["a_hat"])
    )
    rows["self-tuning (RLS + CT)"] = dict(
        **tracking_metrics(tr_st, late_s=LATE_S),
        max_error_rad=float(en_st.max()),
        time_of_max_error_s=float(t_st[en_st.argmax()]),
        time_a_hat_physically_inconsistent_s=float((~consistent).sum() * dt),
        last_time_inconsistent_s=float(t_st[np.nonzero(~consistent)[0].max()]) if (~consistent).any() else 0.0,
        time_to_1pct_s=_time_within(t_st, ratio_st, 0.01),
        a_hat_over_a_at_5s=ratio_st[i5].tolist(),
        a_hat_over_a_final=ratio_st[-1].tolist(),
    )

    # ---- 4. the non-adaptive baseline with the same wrong model
    tr_ct, _ = run(3)
    rows["computed torque, fixed 0.5 a"] = tracking_metrics(tr_ct, late_s=LATE_S)

    # ---- figures
    sm_colors = dict(zip(sm, ("tab:red", "tab:orange", "tab:blue"), strict=True))
    fig, axes = plt.subplots(3, 2, figsize=(14, 11))
    win = (1.40, 1.50)  # zoom window for the chattering
    for k, (name, tr) in enumerate(sm.items()):
        t = np.asarray(tr.t)
        w = (t >= win[0]) & (t <= win[1])
        lw = 0.6 if k == 0 else 0.9
        axes[0, 0].semilogy(t, error_norm(tr), color=sm_colors[name], label=name)
        axes[0, 1].plot(t, np.asarray(tr.info["s"][:, 1]), color=sm_colors[name], lw=lw, label=name)
        for j in range(2):
            axes[1, j].plot(t, np.asarray(tr.tau[:, j]), color=sm_colors[name], lw=lw, label=name)
            axes[2, j].plot(t[w], np.asarray(tr.tau[w, j]), ".-", color=sm_colors[name], lw=lw, ms=2.5, label=name)
    axes[0, 0].set(title="tracking error (a_hat = 0.8 a)", xlabel="t [s]", ylabel="|e| [rad]")
    axes[0, 1].set(
        title="joint 2 sliding variable s2 = e2_dot + 10 e2", xlabel="t [s]", ylabel="s2 [rad/s]", ylim=(-0.15, 0.15)
    )
    for j in range(2):
        axes[1, j].set(
            title=f"joint {j + 1} torque at the step ends (aliased where it chatters)",
            xlabel="t [s]",
            ylabel=f"tau{j + 1} [N m]",
        )
        axes[2, j].set(
            title=f"joint {j + 1} torque, zoom {win[0]}-{win[1]} s (every step, dt = {dt:g} s)",
            xlabel="t [s]",
            ylabel=f"tau{j + 1} [N m]",
        )
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"Sliding mode, K = {SM_K.tolist()} N m, Lambda = {LAMBDA.tolist()} 1/s: sgn vs boundary layers")
    fig.tight_layout()
    fig.savefig(path / "sliding_mode.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    ax = axes[0, 0]
    for name, tr, c in (
        ("Slotine-Li adaptive (a_hat0 = 0.5 a)", tr_ad, "tab:blue"),
        ("self-tuning (a_hat0 = 0.5 a)", tr_st, "tab:green"),
        ("computed torque, fixed a_hat = 0.5 a", tr_ct, "tab:gray"),
    ):
        ax.semilogy(np.asarray(tr.t), np.maximum(error_norm(tr), 1e-14), color=c, label=name)
    ax.set(title="tracking error", xlabel="t [s]", ylabel="|e| [rad]")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    ax.semilogy(t_ad, V, color="tab:blue", label="V = 1/2 (s^T M s + a~^T Gamma^-1 a~)")
    ax.set(title="Slotine-Li: Lyapunov function", xlabel="t [s]", ylabel="V [J]")
    ax2 = ax.twinx()
    ax2.plot(t_ad, Vdot, color="tab:orange", lw=2.5, alpha=0.5, label="dV/dt = -s^T K_D s")
    ax2.plot(t_ad, Vdot_num, "--", color="k", lw=0.8, label="dV/dt numerical")
    ax2.set_ylabel("dV/dt [W]")
    ax2.set_ylim(1.1 * min(Vdot.min(), Vdot_num.min()), 0.05 * abs(Vdot.min()))
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="center right")
    names = sj.BASE_PARAMETER_NAMES
    for ax, ratio, t, title in (
        (axes[1, 0], ratio_ad, t_ad, "Slotine-Li: a_hat_i / a_i"),
        (axes[1, 1], ratio_st, t_st, "self-tuning (RLS): a_hat_i / a_i"),
    ):
        for i in range(7):
            ax.plot(t, ratio[:, i], label=names[i])
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set(title=title, xlabel="t [s]", ylabel="a_hat / a [-]")
        ax.legend(fontsize=7, ncol=4)
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path / "adaptive.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    snap_t = np.array([0.0, 0.5, 1.0, 1.5, min(2.5, t1)])
    idx = [int(round(s / dt)) for s in snap_t]
    ref_qs = np.asarray(q_ref)[idx]
    bl = f"sliding mode, boundary layer {SM_PHIS[-1]}"
    for ax, (name, tr, c) in zip(
        axes, ((bl, sm[bl], "tab:blue"), ("Slotine-Li adaptive", tr_ad, "tab:green")), strict=True
    ):
        tip = np.asarray(tips[name])
        ax.plot(tip_ref[:, 0], tip_ref[:, 1], "k-", lw=0.8, label="reference tip path")
        ax.plot(tip[:, 0], tip[:, 1], color=c, lw=1, label="tip path")
        draw_arm(ax, p, np.asarray(tr.q)[idx], snap_t, color=c, label="arm", ref_qs=ref_qs)
        ax.set_title(name)
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path / "arm_snapshots.png", dpi=120)
    plt.close(fig)

    figures = ["sliding_mode.png", "adaptive.png", "arm_snapshots.png"]
    result = dict(
        figures=[str(path / f) for f in figures],
        runs=rows,
        settings=dict(
            t1=t1,
            dt=dt,
            e0=E0.tolist(),
            sliding=dict(a_hat="0.8 a", Lambda=LAMBDA.tolist(), K=SM_K.tolist(), boundary_layers=list(SM_PHIS)),
            adaptive=dict(a_hat0="0.5 a", Lambda=LAMBDA.tolist(), K_D=AD_KD.tolist(), Gamma=AD_GAMMA.tolist()),
            self_tuning=dict(a_hat0="0.5 a", omega=ST_OMEGA, P0=ST_P0, filter_bandwidth=ST_LAMBDA_F),
        ),
    )
    write_json(path / "control_robust_adaptive.json", result)

    print(f"{'controller':40s} {'rms |e|':>9s} {'max|e| last 2s':>14s} {'final':>9s} {'max |tau|':>12s}")
    for name, r in rows.items():
        tm = "/".join(f"{v:.0f}" for v in r["max_torque_Nm"])
        print(
            f"{name:40s} {r['rms_error_rad']:9.2e} {r['max_error_late_rad']:14.2e} "
            f"{r['final_error_rad']:9.2e} {tm:>12s}"
        )
    for name in sm:
        r = rows[name]
        print(
            f"{name}: tau total variation {r['tau_total_variation_per_s'][0]:.0f}/"
            f"{r['tau_total_variation_per_s'][1]:.0f} N m/s, s sign changes "
            f"{r['s_sign_changes_per_s'][0]:.0f}/{r['s_sign_changes_per_s'][1]:.0f} per s, "
            f"max |s| (last 2 s) {r['max_abs_s_last_2s'][0]:.1e}/{r['max_abs_s_last_2s'][1]:.1e} rad/s, "
            f"layer rate eig(M^-1 K/phi) median {r['layer_rate_median_per_s']:.0f}, "
            f"max {r['layer_rate_max_per_s']:.0f} 1/s (RK4 limit 2.785/dt = {r['rk4_limit_per_s']:.0f})"
        )
    r = rows["Slotine-Li adaptive"]
    print(
        f"Slotine-Li: V {r['V0']:.3g} -> {r['V_final']:.3g} J (max increase {r['V_max_increase']:.1e}), "
        f"Vdot closed vs numerical {r['Vdot_closed_vs_numerical_rel']:.1e} (rel); a_hat/a at t1: "
        + " ".join(f"{v:.2f}" for v in r["a_hat_over_a_final"])
    )
    r = rows["self-tuning (RLS + CT)"]
    print(
        f"self-tuning: all a_hat within 1 % after {r['time_to_1pct_s']:.2f} s; a_hat/a at t1: "
        + " ".join(f"{v:.4f}" for v in r["a_hat_over_a_final"])
        + f"; transient max |e| {r['max_error_rad']:.2f} rad at {r['time_of_max_error_s']:.2f} s, a_hat not a "
        f"physical arm (M_hat indefinite) for {r['time_a_hat_physically_inconsistent_s']:.2f} s "
        f"(last at {r['last_time_inconsistent_s']:.2f} s)"
    )
    print(f"figures in {path}")
    return result


if __name__ == "__main__":
    cli(main)
