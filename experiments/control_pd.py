"""Gravity compensation + PD set-point regulation on the default (vertical) arm, with the
Lyapunov function of the notes along the run, and what happens without gravity compensation.

    python experiments/control_pd.py [--quick] [--out DIR]

The law is tau = -Kp (q - q_d) - Kd qd + g_hat(q). With exact compensation
V = 1/2 (qd^T M qd + e^T Kp e) decreases, Vdot = -qd^T (Kd + D) qd (closed form, compared with
the numerical derivative of V along the simulated run), and q -> q_d. With g_hat = 0 (base
parameters g1 = g2 = 0) the arm settles where Kp (q_d - q) = g(q): a steady-state error
that shrinks like 1/Kp, and V is no longer a Lyapunov function of (q_d, 0).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import cli, draw_arm, lyapunov_check, out_dir, settling_time, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.control import gravity_pd_V, gravity_pd_Vdot  # noqa: E402

Q0 = np.array([0.0, 0.0])
Q_D = np.array([0.8, 0.6])
KP = np.array([120.0, 40.0])  # N m / rad
KD = np.array([25.0, 4.0])  # N m s / rad


@jax.jit
def _steady_state(p, a_hat, Kp, q_d):
    """Equilibrium of the PD + g_hat law: Kp (q_d - q) = g(q) - g_hat(q), by fixed-point iteration."""

    def step(_, q):
        return q_d - (sj.gravity_torque(p, q) - sj.gravity_torque(a_hat, q)) / Kp

    return jax.lax.fori_loop(0, 200, step, q_d)


def main(quick: bool = False, out: str | None = None) -> dict:
    p = sj.default_arm()
    a = sj.base_parameters(p)
    path = out_dir("control_pd", out)
    t1, dt = (2.0, 1e-3) if quick else (4.0, 1e-3)

    # g1 = g2 = 0 in the model: no gravity compensation (entries 5, 6 of a)
    a_nog = a.at[5:].set(0.0)
    cases = {
        "exact gravity compensation": (a, KP),
        "no gravity compensation": (a_nog, KP),
        "no gravity compensation, 4 Kp": (a_nog, 4 * KP),
    }

    @eqx.filter_jit
    def run(ctrl):
        tr = sj.simulate(p, ctrl, jnp.asarray(Q0), jnp.zeros(2), t1=t1, dt=dt)
        V = jax.vmap(lambda t, q, qd: gravity_pd_V(p, ctrl, t, q, qd))(tr.t, tr.q, tr.qd)
        Vdot = jax.vmap(lambda t, q, qd: gravity_pd_Vdot(p, ctrl, t, q, qd))(tr.t, tr.q, tr.qd)
        return tr, V, Vdot

    runs, rows = {}, []
    for name, (a_hat, Kp) in cases.items():
        ctrl = sj.GravityPD(jnp.asarray(Q_D), a_hat, Kp=jnp.asarray(Kp), Kd=jnp.asarray(KD))
        tr, V, Vdot = jax.tree.map(np.asarray, run(ctrl))  # numpy from here: no eager jax ops
        t, q, e = np.asarray(tr.t), np.asarray(tr.q), np.asarray(tr.e)
        V, Vdot = np.asarray(V), np.asarray(Vdot)
        lyap, Vdot_num = lyapunov_check(t, V, Vdot)
        q_ss = np.asarray(_steady_state(p, a_hat, jnp.asarray(Kp), jnp.asarray(Q_D)))
        runs[name] = dict(tr=tr, V=V, Vdot=Vdot, Vdot_num=Vdot_num)
        rows.append(
            dict(
                case=name,
                Kp=np.asarray(Kp).tolist(),
                final_error_rad=np.abs(e[-1]).tolist(),
                predicted_steady_state_error_rad=np.abs(q_ss - Q_D).tolist(),
                final_vs_predicted_rad=float(np.abs(q[-1] - q_ss).max()),
                settling_2pct_s=settling_time(t, e, Q_D - Q0),
                max_torque_Nm=np.abs(np.asarray(tr.tau)).max(axis=0).tolist(),
                **lyap,
                diverged=bool(tr.diverged),
            )
        )

    # ---- figures
    colors = dict(zip(cases, ("tab:blue", "tab:red", "tab:orange"), strict=True))
    fig, axes = plt.subplots(3, 2, figsize=(11, 9), sharex=True)
    for name, r in runs.items():
        tr = r["tr"]
        t = np.asarray(tr.t)
        for j in range(2):
            axes[0, j].plot(t, np.asarray(tr.q[:, j]), color=colors[name], label=name)
            axes[1, j].plot(t, np.asarray(tr.e[:, j]), color=colors[name], label=name)
            axes[2, j].plot(t, np.asarray(tr.tau[:, j]), color=colors[name], label=name)
    for j in range(2):
        axes[0, j].axhline(Q_D[j], color="k", ls="--", lw=0.8, label="q_d")
        axes[0, j].set(title=f"joint {j + 1}: angle", ylabel=f"theta{j + 1} [rad]")
        axes[1, j].axhline(0, color="k", lw=0.5)
        axes[1, j].set(title=f"joint {j + 1}: error e = q - q_d", ylabel=f"e{j + 1} [rad]")
        axes[2, j].set(title=f"joint {j + 1}: torque", ylabel=f"tau{j + 1} [N m]", xlabel="t [s]")
        for i in range(3):
            axes[i, j].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"Gravity compensation + PD: set point q_d = {Q_D.tolist()} rad from q0 = {Q0.tolist()}")
    fig.tight_layout()
    fig.savefig(path / "pd_response.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, r in runs.items():
        t = np.asarray(r["tr"].t)
        axes[0].semilogy(t, np.maximum(r["V"], 1e-16), color=colors[name], label=name)
    axes[0].set(title="Lyapunov function V = 1/2 (qd^T M qd + e^T Kp e)", xlabel="t [s]", ylabel="V [J]")
    axes[0].legend(fontsize=8)
    axes[0].grid(alpha=0.3, which="both")
    for name in ("exact gravity compensation", "no gravity compensation"):
        r = runs[name]
        t = np.asarray(r["tr"].t)
        axes[1].plot(t, r["Vdot"], color=colors[name], lw=2.5, alpha=0.5, label=f"{name}: -qd^T (Kd + D) qd")
        axes[1].plot(t, r["Vdot_num"], "--", color=colors[name], lw=1, label=f"{name}: dV/dt numerical")
    axes[1].set(title="dV/dt: closed form vs numerical derivative of V", xlabel="t [s]", ylabel="dV/dt [W]")
    axes[1].set_xlim(0, min(1.0, t1))
    axes[1].legend(fontsize=7)
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path / "lyapunov.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 6))
    snap_t = [0.0, 0.1, 0.2, 0.4, t1]
    for ax, name in zip(axes, ("exact gravity compensation", "no gravity compensation"), strict=True):
        tr = runs[name]["tr"]
        idx = [int(round(s / dt)) for s in snap_t]
        draw_arm(
            ax,
            p,
            np.asarray(tr.q)[idx],
            snap_t,
            color=colors[name],
            time_format="t = {:.2f} s",
            times_in_legend=True,
            fade=0.25,
            target=Q_D,
            reach=True,
        )
        ax.set_title(f"{name}\nfinal error {np.abs(np.asarray(tr.info['e'][-1])).max():.1e} rad", fontsize=10)
        ax.set(xlim=(-0.3, 0.75), ylim=(-0.3, 0.75))
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle("Arm snapshots (gravity along -y)")
    fig.tight_layout()
    fig.savefig(path / "arm_snapshots.png", dpi=120)
    plt.close(fig)

    figures = ["pd_response.png", "lyapunov.png", "arm_snapshots.png"]
    result = dict(
        figures=[str(path / f) for f in figures],
        runs=rows,
        settings=dict(q0=Q0.tolist(), q_d=Q_D.tolist(), Kp=KP.tolist(), Kd=KD.tolist(), t1=t1, dt=dt),
    )
    write_json(path / "control_pd.json", result)

    print(
        f"{'case':32s} {'final |e| [rad]':>20s} {'predicted e_ss':>20s} {'settle [s]':>10s} "
        f"{'V0 [J]':>8s} {'V(t1)':>9s} {'max dV>0':>9s} {'Vdot rel':>9s}"
    )
    for r in rows:
        fe = "/".join(f"{v:.1e}" for v in r["final_error_rad"])
        pe = "/".join(f"{v:.1e}" for v in r["predicted_steady_state_error_rad"])
        print(
            f"{r['case']:32s} {fe:>20s} {pe:>20s} {r['settling_2pct_s']:10.3f} {r['V0']:8.2f} "
            f"{r['V_final']:9.2e} {r['V_max_increase']:9.1e} {r['Vdot_closed_vs_numerical_rel']:9.1e}"
        )
    print("(Vdot rel: max |numerical dV/dt - closed form| / max |closed form|; the closed form assumes exact g_hat)")
    print(f"figures in {path}")
    return result


if __name__ == "__main__":
    cli(main)
