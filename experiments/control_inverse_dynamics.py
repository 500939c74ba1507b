"""The inverse-dynamics family on a periodic reference: feedforward (FF), feedforward + PD,
feedback + PD and computed torque (CT), with the exact model and with a 20 % model error
(a_hat = 0.8 a), all from the same initial error.

    python experiments/control_inverse_dynamics.py [--quick] [--out DIR]

With the exact model, computed torque makes the error obey the linear ODE
e_dd + Kd e_d + Kp e = 0 exactly; the simulated error is compared with that ODE's analytic
solution exp(A t) [e0, e_d0], A = [[0, 1], [-Kp, -Kd]] per joint. The PD gains of FF+PD and
FB+PD act on torque (N m / rad), so they are the CT gains (1/s^2, 1/s) scaled by the diagonal
of the mass matrix at the start of the reference, for a comparable bandwidth.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import Bundle, cli, draw_arm, error_norm, out_dir, periodic_reference, tracking_metrics, write_json  # noqa: E402

import scarajax as sj  # noqa: E402

OMEGA_CT = 10.0  # computed-torque error dynamics: critically damped at 10 rad/s
E0 = np.array([0.05, -0.05])  # initial position error (rad); the velocity starts on the reference
CONTROLLERS = ("FF", "FF+PD", "FB+PD", "CT")
MODELS = {"exact model": 1.0, "20% model error (0.8 a)": 0.8}
LATE_S = np.pi / 2  # the "late" window: the last half period of the reference (s)


@jax.jit
def ode_solution(Kp, Kd, e0, ed0, t):
    """Analytic solution of e_dd + Kd e_d + Kp e = 0 per joint: exp(A t) [e0, ed0]."""

    def joint(kp, kd, x0):
        A = jnp.array([[0.0, 1.0], [-kp, -kd]])
        return jax.vmap(lambda s: (jax.scipy.linalg.expm(A * s) @ x0)[0])(t)

    return jnp.stack([joint(Kp[j], Kd[j], jnp.array([e0[j], ed0[j]])) for j in range(2)], axis=1)


def _row(tr, model, name) -> dict:
    return dict(model=model, controller=name, **tracking_metrics(tr, late_s=LATE_S))


def main(quick: bool = False, out: str | None = None) -> dict:
    p = sj.default_arm()
    a = sj.base_parameters(p)
    path = out_dir("control_inverse_dynamics", out)
    t1, dt, save_every = (3.0, 1e-3, 5) if quick else (2 * np.pi, 1e-3, 2)

    ref = periodic_reference()
    r0 = ref(0.0)
    q0, qd0 = r0.q + jnp.asarray(E0), r0.qd
    Kp_ct, Kd_ct = sj.ComputedTorque.critically_damped(OMEGA_CT)
    m_diag = jnp.diag(sj.mass_matrix(p, r0.q))
    Kp_pd, Kd_pd = m_diag * Kp_ct, m_diag * Kd_ct

    def members(a_hat):
        return (
            sj.InverseDynamicsFF(ref, a_hat),
            sj.InverseDynamicsFFPD(ref, a_hat, Kp=Kp_pd, Kd=Kd_pd),
            sj.InverseDynamicsFBPD(ref, a_hat, Kp=Kp_pd, Kd=Kd_pd),
            sj.ComputedTorque(ref, a_hat, Kp=Kp_ct, Kd=Kd_ct),
        )

    @eqx.filter_jit
    def run(ctrl, q_init):
        return sj.simulate(p, ctrl, q_init, qd0, t1=t1, dt=dt, save_every=save_every)

    runs, rows = {}, []
    for model, scale in MODELS.items():
        for i, name in enumerate(CONTROLLERS):
            tr = jax.tree.map(np.asarray, run(Bundle(members(a * scale), jnp.asarray(i)), q0))
            runs[(model, name)] = tr
            rows.append(_row(tr, model, name))
    # open loop from the reference's own initial state: FF alone, exact model
    tr_ff0 = jax.tree.map(np.asarray, run(Bundle(members(a), jnp.asarray(0)), r0.q))
    rows.append(_row(tr_ff0, "exact model", "FF, e0 = 0"))

    # computed torque vs the analytic solution of its linear error ODE
    ode = {}
    for model in MODELS:
        tr = runs[(model, "CT")]
        e_ode = np.asarray(ode_solution(Kp_ct, Kd_ct, E0, np.zeros(2), tr.t))
        dev = np.abs(np.asarray(tr.e) - e_ode)
        ode[model] = dict(e_ode=e_ode, max_dev_rad=float(dev.max()), max_dev_rel=float(dev.max() / np.abs(E0).max()))

    # ---- figures
    colors = dict(zip(CONTROLLERS, ("tab:red", "tab:orange", "tab:green", "tab:blue"), strict=True))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, model in zip(axes, MODELS, strict=True):
        for name in CONTROLLERS:
            tr = runs[(model, name)]
            ax.semilogy(np.asarray(tr.t), np.maximum(error_norm(tr), 1e-14), color=colors[name], label=name)
        ax.set(title=f"tracking error, {model}", xlabel="t [s]", ylabel="|e| = |q - q_d| [rad]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path / "tracking_errors.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    for col, model in enumerate(MODELS):
        for name in CONTROLLERS:
            tr = runs[(model, name)]
            for j in range(2):
                axes[j, col].plot(np.asarray(tr.t), np.asarray(tr.tau[:, j]), color=colors[name], label=name)
        for j in range(2):
            axes[j, col].set(title=f"joint {j + 1} torque, {model}", ylabel=f"tau{j + 1} [N m]")
            axes[j, col].grid(alpha=0.3)
        axes[1, col].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path / "torques.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    tr = runs[("exact model", "CT")]
    t = np.asarray(tr.t)
    e_ode = ode["exact model"]["e_ode"]
    for j in range(2):
        axes[j].plot(t, np.asarray(tr.e[:, j]), color="tab:blue", lw=3, alpha=0.5, label="simulated, exact")
        axes[j].plot(t, e_ode[:, j], "k--", lw=1, label="analytic: e_dd + Kd e_d + Kp e = 0")
        tr_err = runs[("20% model error (0.8 a)", "CT")]
        axes[j].plot(t, np.asarray(tr_err.e[:, j]), color="tab:purple", lw=1, label="simulated, 0.8 a")
        axes[j].set(title=f"computed torque: error of joint {j + 1}", xlabel="t [s]", ylabel=f"e{j + 1} [rad]")
        axes[j].set_xlim(0, 1.0)
        axes[j].grid(alpha=0.3)
        axes[j].legend(fontsize=8)
    for model, c in zip(MODELS, ("tab:blue", "tab:purple"), strict=True):
        tr_m = runs[(model, "CT")]
        dev = np.abs(np.asarray(tr_m.e) - ode[model]["e_ode"]).max(axis=1)
        axes[2].semilogy(t, np.maximum(dev, 1e-17), color=c, label=model)
    axes[2].set(title="|e_simulated - e_analytic| (max over joints)", xlabel="t [s]", ylabel="deviation [rad]")
    axes[2].grid(alpha=0.3, which="both")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path / "ct_error_ode.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    snap_t = np.array([0.0, 0.4, 0.8, 1.2, 1.6])
    ref_qs = np.asarray(jax.vmap(lambda s: ref(s).q)(jnp.asarray(snap_t)))
    model = "20% model error (0.8 a)"
    tip_ref = np.asarray(jax.vmap(lambda s: sj.forward_kinematics(p, ref(s).q))(runs[(model, "CT")].t))
    for ax, name in zip(axes, ("FF", "CT"), strict=True):
        tr = runs[(model, name)]
        idx = [int(round(s / (dt * save_every))) for s in snap_t]
        tip = np.asarray(jax.vmap(lambda q: sj.forward_kinematics(p, q))(tr.q))
        ax.plot(tip_ref[:, 0], tip_ref[:, 1], "k-", lw=0.8, label="reference tip path")
        ax.plot(tip[:, 0], tip[:, 1], color=colors[name], lw=1, label=f"{name} tip path")
        draw_arm(ax, p, np.asarray(tr.q)[idx], snap_t, color=colors[name], label=f"{name} arm", ref_qs=ref_qs)
        ax.set_title(f"{name}, {model}", fontsize=10)
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path / "arm_snapshots.png", dpi=120)
    plt.close(fig)

    figures = ["tracking_errors.png", "torques.png", "ct_error_ode.png", "arm_snapshots.png"]
    result = dict(
        figures=[str(path / f) for f in figures],
        runs=rows,
        ct_vs_linear_ode={m: dict(max_dev_rad=v["max_dev_rad"], max_dev_rel=v["max_dev_rel"]) for m, v in ode.items()},
        settings=dict(
            t1=float(t1),
            dt=dt,
            e0=E0.tolist(),
            Kp_ct=np.asarray(Kp_ct).tolist(),
            Kd_ct=np.asarray(Kd_ct).tolist(),
            Kp_pd=np.asarray(Kp_pd).tolist(),
            Kd_pd=np.asarray(Kd_pd).tolist(),
            reference="FourierSeries(q0=[0.3, 0.8], a=[[0.4, 0.1], [0.3, -0.2]], b=[[0, 0.1], [0.2, 0]], omega=2)",
        ),
    )
    write_json(path / "control_inverse_dynamics.json", result)

    print(f"{'model':26s} {'controller':10s} {'rms |e|':>9s} {'late max':>9s} {'final':>9s} {'max |tau|':>16s}")
    for r in rows:
        tm = "/".join(f"{v:.0f}" for v in r["max_torque_Nm"])
        print(
            f"{r['model']:26s} {r['controller']:10s} {r['rms_error_rad']:9.2e} {r['max_error_late_rad']:9.2e} "
            f"{r['final_error_rad']:9.2e} {tm:>16s}"
        )
    for m, v in ode.items():
        print(f"CT error vs analytic e_dd + Kd e_d + Kp e = 0, {m}: max deviation {v['max_dev_rad']:.2e} rad")
    print(f"(late max: max |e| over the last pi/2 s; |e0| = {np.linalg.norm(E0):.3f} rad) figures in {path}")
    return result


if __name__ == "__main__":
    cli(main)
