"""Model reference adaptive control (MRAC) against Slotine-Li adaptive and self-tuning control
under the same 30 % model error on random arms.

    python experiments/mrac_comparison.py [--quick] [--out DIR]

Every arm is drawn by `sj.random_arm`; every controller starts from the same wrong estimate,
each base parameter 30 % off (random sign). The command is the README's periodic reference;
MRAC's reference model (bandwidth omega_m, damping zeta_m per joint) turns it into the motion
the arm must follow. That model is linear, so its periodic steady state is again a Fourier
series (each harmonic multiplied by the model's frequency response): Slotine-Li and the
self-tuning controller are given exactly that motion as their reference, so all three aim at
the same desired motion q_des(t). Every arm starts 0.05 rad off q_des(0) in each joint.
MRAC's reference model starts where the arm starts (its default), so its own desired motion
is the model's transient from there into q_des; Slotine-Li and self-tuning must remove the
initial error themselves. With the model in its steady state from t = 0 MRAC would be
Slotine-Li on q_des exactly (the same law, the same gains).

Reported per controller, over the arms (median and worst): the error to each controller's own
reference (MRAC: the model's output q_m; the others: q_des) and to the common q_des, the
relative error |a_hat - a| / |a| of the parameter estimate (final and largest), the peak torque
(over the run and over the first 0.5 s, the start-up transient), and for MRAC the Lyapunov
function V = 1/2 (s^T M s + a~^T Gamma^-1 a~) along the run (never increasing). A run that
diverges is flagged and left out of the summaries. All runs share one compiled simulation (a
`Bundle` of the three controllers, vmapped over the arms).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import Bundle, cli, out_dir, periodic_reference, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.control import mrac_V  # noqa: E402

MODEL_ERROR = 0.3
E0 = np.array([0.05, -0.05])  # rad, the start off the desired motion
OMEGA_M, ZETA_M = 10.0, 1.0  # the reference model (rad/s, -)
LAMBDA = 5.0  # 1/s, MRAC and Slotine-Li
KD_SCALE = 20.0  # K_D = 20 diag(m11_hat, m22_hat), MRAC and Slotine-Li (1/s times the inertia)
GAMMA_SCALE = 20.0  # Gamma = 20 a_hat0^2 (relative adaptation rates), MRAC and Slotine-Li
ST_OMEGA, ST_P0_SCALE, ST_LAMBDA_F = 10.0, 10.0, 20.0  # self-tuning: CT bandwidth, P0 = 10 a_hat0^2, filter
TRANSIENT_S = 0.5  # s, the start-up window of the transient torque
NAMES = ("MRAC", "Slotine-Li adaptive", "self-tuning (RLS + CT)")
COLORS = dict(zip(NAMES, ("tab:blue", "tab:orange", "tab:green"), strict=True))


def model_steady_state(command: sj.FourierSeries, omega_m, zeta_m) -> sj.FourierSeries:
    r"""The reference model's periodic output for a Fourier-series command: harmonic $k$ of
    joint $j$ multiplied by $H_j(ik\omega) = \omega_{m,j}^2 / (\omega_{m,j}^2 - (k\omega)^2 +
    2i\zeta_{m,j}\omega_{m,j}k\omega)$; $a\sin + b\cos = \mathrm{Im}[(a + ib)e^{ik\omega t}]$, so
    $(a', b') = (\mathrm{Re}, \mathrm{Im})$ of $H(a + ib)$. The DC gain is 1."""
    a, b = np.asarray(command.a), np.asarray(command.b)
    w = float(command.omega) * np.arange(1, a.shape[1] + 1)
    wm, zm = np.broadcast_to(omega_m, (2,))[:, None], np.broadcast_to(zeta_m, (2,))[:, None]
    H = wm**2 / (wm**2 - w[None, :] ** 2 + 2j * zm * wm * w[None, :])
    c = H * (a + 1j * b)
    return sj.FourierSeries(q0=command.q0, a=jnp.asarray(c.real), b=jnp.asarray(c.imag), omega=command.omega)


def wrong_model(a, key):
    sign = jnp.where(jax.random.bernoulli(key, 0.5, a.shape), 1.0, -1.0)
    return a * (1.0 + MODEL_ERROR * sign)


def members(a_hat0, command, q_des):
    """The three controllers for one arm, all from the same wrong estimate."""
    K_D = KD_SCALE * jnp.stack([a_hat0[1], a_hat0[2]])
    Gamma = GAMMA_SCALE * a_hat0**2
    Kp, Kd = sj.ComputedTorque.critically_damped(ST_OMEGA)
    return (
        sj.ModelReferenceAdaptive(
            command,
            a_hat0,
            omega_m=jnp.full(2, OMEGA_M),
            zeta_m=jnp.full(2, ZETA_M),
            Lambda=jnp.full(2, LAMBDA),
            K_D=K_D,
            Gamma=Gamma,
        ),
        sj.Adaptive(q_des, a_hat0, Lambda=jnp.full(2, LAMBDA), K_D=K_D, Gamma=Gamma),
        sj.SelfTuning(q_des, a_hat0, Kp=Kp, Kd=Kd, P0=ST_P0_SCALE * a_hat0**2, filter_bandwidth=ST_LAMBDA_F),
    )


def _rms(x, axis=None):
    return np.sqrt(np.mean(np.asarray(x) ** 2, axis=axis))


def main(quick: bool = False, out: str | None = None) -> dict:
    path = out_dir("mrac_comparison", out)
    n_arms, t1, dt, save_every = (2, 3.0, 1e-3, 10) if quick else (6, 10.0, 1e-3, 10)
    late_s = 1.0
    command = periodic_reference()
    q_des = model_steady_state(command, OMEGA_M, ZETA_M)
    plants = sj.random_arm(jax.random.key(2024), (n_arms,))
    a = sj.base_parameters(plants)
    a_hat0 = jax.vmap(wrong_model)(a, jax.random.split(jax.random.key(2025), n_arms))
    stacked = jax.vmap(lambda x: members(x, command, q_des))(a_hat0)
    r0 = q_des(0.0)
    q0, qd0 = r0.q + jnp.asarray(E0), r0.qd

    @jax.jit
    def run(index):
        def one(p, ms):
            c = Bundle(ms, index)
            tr = sj.simulate(p, c, q0, qd0, t1=t1, dt=dt, save_every=save_every)
            V = jax.vmap(lambda t, q, qd, z: mrac_V(p, ms[0], t, q, qd, z))(tr.t, tr.q, tr.qd, tr.z[0])
            return tr, V

        return jax.vmap(one)(plants, stacked)

    t = None
    des = None
    series, rows, arms = {}, {}, []
    for index, name in enumerate(NAMES):
        tr, V = run(jnp.asarray(index))
        tr, V = jax.tree.map(np.asarray, (tr, V))
        if t is None:
            t = tr.t[0]
            des = np.asarray(jax.vmap(lambda s: q_des(s).q)(jnp.asarray(t)))
        e_des = np.linalg.norm(tr.q - des[None], axis=-1)  # (arms, n)
        e_own = np.linalg.norm(tr.info["e_m"], axis=-1) if index == 0 else e_des
        a_err = (
            np.linalg.norm(tr.info["a_hat"] - np.asarray(a)[:, None, :], axis=-1)
            / np.linalg.norm(np.asarray(a), axis=-1)[:, None]
        )
        late = t >= t[-1] - late_s
        start = t <= TRANSIENT_S
        diverged = tr.diverged.astype(bool)
        per_arm = []
        for i in range(n_arms):
            if diverged[i]:
                per_arm.append(dict(arm=i, diverged=True))
                continue
            row = dict(
                arm=i,
                diverged=False,
                rms_error_own_rad=float(_rms(e_own[i])),
                max_error_own_late_rad=float(e_own[i, late].max()),
                rms_error_desired_rad=float(_rms(e_des[i])),
                max_error_desired_rad=float(e_des[i].max()),
                max_error_desired_late_rad=float(e_des[i, late].max()),
                param_rel_error_final=float(a_err[i, -1]),
                param_rel_error_max=float(a_err[i].max()),
                peak_torque_Nm=np.abs(tr.tau[i]).max(axis=0).tolist(),
                peak_torque_start_Nm=np.abs(tr.tau[i, start]).max(axis=0).tolist(),
                rms_torque_Nm=_rms(tr.tau[i], axis=0).tolist(),
            )
            if index == 0:
                rise = float(np.diff(V[i]).max() / V[i, 0])
                # the model's output settles on q_des (checks model_steady_state)
                model_late = float(np.abs(tr.info["q_m"][i, late] - des[late]).max())
                row.update(V0=float(V[i, 0]), V_final=float(V[i, -1]), V_max_rise_rel=rise)
                row.update(q_m_vs_q_des_late_rad=model_late)
            per_arm.append(row)
        ok = [r for r in per_arm if not r["diverged"]]

        def summary(key, rows=ok):
            v = np.array([np.max(r[key]) for r in rows])
            return dict(median=float(np.median(v)), max=float(v.max())) if len(v) else None

        keys = (
            "rms_error_own_rad",
            "max_error_own_late_rad",
            "rms_error_desired_rad",
            "max_error_desired_rad",
            "max_error_desired_late_rad",
            "param_rel_error_final",
            "param_rel_error_max",
            "peak_torque_Nm",
            "peak_torque_start_Nm",
        )
        rows[name] = dict(n_diverged=int(diverged.sum()), **{k: summary(k) for k in keys})
        if index == 0:
            rows[name]["V_max_rise_rel"] = summary("V_max_rise_rel")
            rows[name]["q_m_vs_q_des_late_rad"] = summary("q_m_vs_q_des_late_rad")
        arms.append(dict(controller=name, runs=per_arm))
        series[name] = dict(e_own=e_own, e_des=e_des, a_err=a_err, tau=tr.tau, q=tr.q, V=V, q_m=tr.info["q_m"])

    # ---- figures
    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    for name in NAMES:
        s, c = series[name], COLORS[name]
        for i in range(n_arms):
            lab = name if i == 0 else None
            axes[0, 0].semilogy(t, np.maximum(s["e_own"][i], 1e-12), color=c, lw=0.8, label=lab)
            axes[0, 1].semilogy(t, np.maximum(s["e_des"][i], 1e-12), color=c, lw=0.8, label=lab)
            axes[1, 0].plot(t, s["a_err"][i], color=c, lw=0.8, label=lab)
    axes[0, 0].set(
        title="error to each controller's own reference (MRAC: model output q_m)", xlabel="t [s]", ylabel="|e| [rad]"
    )
    axes[0, 1].set(title="error to the common desired motion q_des", xlabel="t [s]", ylabel="|q - q_des| [rad]")
    axes[1, 0].set(
        title=f"parameter estimate error |a_hat - a| / |a| (starts at {MODEL_ERROR:.0%} per entry)",
        xlabel="t [s]",
        ylabel="relative error [-]",
    )
    for i in range(n_arms):
        V = series["MRAC"]["V"][i]
        axes[1, 1].semilogy(t, V / V[0], color="tab:blue", lw=0.8, label="MRAC, one line per arm" if i == 0 else None)
    axes[1, 1].set(title="MRAC Lyapunov function V(t) / V(0)", xlabel="t [s]", ylabel="V / V(0) [-]")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{n_arms} random arms, initial estimate {MODEL_ERROR:.0%} off, start {E0.tolist()} rad off q_des")
    fig.tight_layout()
    fig.savefig(path / "mrac_comparison.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(13, 8), sharex=True)
    cmd = np.asarray(jax.vmap(lambda s: command(s).q)(jnp.asarray(t)))
    for j in range(2):
        ax = axes[0, j]
        ax.plot(t, cmd[:, j], "k:", lw=1, label="command r")
        ax.plot(t, des[:, j], "k-", lw=1, label="q_des (model steady state)")
        ax.plot(t, series["MRAC"]["q_m"][0, :, j], "--", color="tab:purple", lw=1, label="MRAC model output q_m")
        for name in NAMES:
            ax.plot(t, series[name]["q"][0, :, j], color=COLORS[name], lw=0.8, label=name)
        ax.set(title=f"arm 0, joint {j + 1}", ylabel=f"q{j + 1} [rad]")
        ax = axes[1, j]
        for name in NAMES:
            ax.plot(t, series[name]["tau"][0, :, j], color=COLORS[name], lw=0.8, label=name)
        ax.set(title=f"arm 0, joint {j + 1} torque", xlabel="t [s]", ylabel=f"tau{j + 1} [N m]")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path / "mrac_arm0.png", dpi=120)
    plt.close(fig)

    figures = ["mrac_comparison.png", "mrac_arm0.png"]
    result = dict(
        figures=[str(path / f) for f in figures],
        summary=rows,
        runs=arms,
        settings=dict(
            n_arms=n_arms,
            t1=t1,
            dt=dt,
            save_every=save_every,
            late_s=late_s,
            model_error=MODEL_ERROR,
            e0=E0.tolist(),
            arms="sj.random_arm(jax.random.key(2024), (n_arms,))",
            reference_model=dict(omega_m=OMEGA_M, zeta_m=ZETA_M),
            mrac_and_slotine_li=dict(
                Lambda=LAMBDA, K_D=f"{KD_SCALE:g} diag(m11_hat, m22_hat)", Gamma=f"{GAMMA_SCALE:g} a_hat0^2"
            ),
            self_tuning=dict(omega=ST_OMEGA, P0=f"{ST_P0_SCALE:g} a_hat0^2", filter_bandwidth=ST_LAMBDA_F),
        ),
    )
    write_json(path / "mrac_comparison.json", result)

    hdr = ("controller", "rms e_own", f"max e_own last {late_s:g}s", "rms e_des", "max e_des", "a err final")
    hdr += ("a err max", "peak tau", f"peak tau <{TRANSIENT_S:g}s")
    print(
        f"{hdr[0]:24s} {hdr[1]:>10s} {hdr[2]:>16s} {hdr[3]:>10s} {hdr[4]:>10s} {hdr[5]:>12s} {hdr[6]:>10s} "
        f"{hdr[7]:>9s} {hdr[8]:>14s}"
    )
    for name, r in rows.items():
        if r["rms_error_own_rad"] is None:
            print(f"{name:24s} every run diverged")
            continue
        print(
            f"{name:24s} {r['rms_error_own_rad']['median']:10.2e} {r['max_error_own_late_rad']['median']:16.2e} "
            f"{r['rms_error_desired_rad']['median']:10.2e} {r['max_error_desired_rad']['median']:10.2e} "
            f"{r['param_rel_error_final']['median']:12.3f} {r['param_rel_error_max']['median']:10.3f} "
            f"{r['peak_torque_Nm']['median']:9.1f} {r['peak_torque_start_Nm']['median']:14.1f}"
            + (f"  ({r['n_diverged']} diverged)" if r["n_diverged"] else "")
        )
    print(f"(medians over {n_arms} arms; errors in rad, torque in N m)")
    v = rows["MRAC"]["V_max_rise_rel"]
    if v is not None:
        m = rows["MRAC"]["q_m_vs_q_des_late_rad"]["max"]
        print(f"MRAC: largest rise of V between saves, relative to V(0): {v['max']:.1e}; ", end="")
        print(f"|q_m - q_des| over the last {late_s:g} s: {m:.1e} rad")
    print(f"figures in {path}")
    return result


if __name__ == "__main__":
    cli(main)
