"""Linear state feedback on the default arm: linearization, open- and closed-loop poles, pole
placement vs LQR, and step responses of the nonlinear arm with and without an observer.

    python experiments/state_feedback.py [--quick] [--out DIR]

The arm is linearized at a pose q_op; the open-loop poles are shown with the gravity
stiffness K = dg/dq (hanging, the pose, upright) and with gravity compensation (K = 0). Two
designs on the compensated model (pole placement and LQR), each with the full state measured
or with a Luenberger observer estimating the velocities from the angles, are simulated on the
nonlinear arm for a reference step q_op -> q_op + step, and compared with the linear model's
prediction x(t) = A_cl^-1 (exp(A_cl t) - I) B S_D r.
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
from _common import cli, out_dir, settling_time, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.control.linear import closed_loop  # noqa: E402

Q_LQR = np.diag([400.0, 400.0, 1.0, 1.0])
R_LQR = np.eye(2)
POLES = np.array([-6.0, -6.0, -6.0, -6.0])


def _pairs(z) -> list[list[float]]:
    z = np.sort_complex(np.asarray(z, complex))
    return [[float(v.real), float(v.imag)] for v in z]


def _linear_step(lin, F, S_D, r, ts):
    """Linear closed-loop response of q - q_op to the reference offset r from x(0) = 0."""
    cl = closed_loop(lin, F, S_D)
    Acl, b = cl.A, cl.B @ r

    def x_at(t):
        return jnp.linalg.solve(Acl, (jax.scipy.linalg.expm(Acl * t) - jnp.eye(4)) @ b)

    return np.asarray(jax.vmap(x_at)(ts)[:, :2])


def main(quick: bool = False, out: str | None = None) -> dict:
    p = sj.default_arm()
    path = out_dir("state_feedback", out)
    q_op = jnp.array([0.6, 0.4])
    t1, dt, save_every = (2.0, 1e-3, 10) if quick else (3.0, 5e-4, 20)
    steps = [0.2] if quick else [0.2, 0.8]

    # 1. Open-loop poles: gravity stiffness at three poses, and K = 0 under compensation.
    poses = {"hanging [-pi/2, 0]": [-np.pi / 2, 0.0], "q_op [0.6, 0.4]": q_op, "upright [pi/2, 0]": [np.pi / 2, 0.0]}
    open_loop = {
        f"gravity, {k}": np.linalg.eigvals(np.asarray(sj.linearize(p, jnp.asarray(v)).A)) for k, v in poses.items()
    }
    lin = sj.linearize(p, q_op, gravity_compensated=True)
    open_loop["compensated (K = 0), q_op"] = np.linalg.eigvals(np.asarray(lin.A))
    exact = sj.linearize(p, q_op, gravity_compensated=True, exact=True)
    spec_vs_exact = float(jnp.max(jnp.abs(exact.A - lin.A)) / jnp.max(jnp.abs(lin.A)))

    # 2. Designs on the compensated model.
    F_pp = sj.place_poles(lin, POLES)
    F_lqr, P = sj.lqr(lin, Q_LQR, R_LQR)
    A, B = np.asarray(lin.A), np.asarray(lin.B)
    Pn = np.asarray(P)
    riccati = A.T @ Pn + Pn @ A - Pn @ B @ np.linalg.solve(R_LQR, B.T) @ Pn + Q_LQR
    riccati_residual = float(np.abs(riccati).max() / np.abs(Pn).max())
    L = sj.observer_gain(lin, poles=jnp.full(4, -30.0))
    closed = {
        "pole placement A - B F (-6, x4)": np.linalg.eigvals(A - B @ np.asarray(F_pp)),
        "LQR A - B F": np.linalg.eigvals(A - B @ np.asarray(F_lqr)),
        "observer A - L C (-30, x4)": np.linalg.eigvals(A - np.asarray(L) @ np.asarray(lin.C)),
    }

    fig, ax = plt.subplots(figsize=(7, 6.5))
    for (name, z), m in zip(open_loop.items(), "oxs^", strict=True):
        ax.plot(z.real, z.imag, m, mfc="none", ms=9, label=f"open loop: {name}")
    for (name, z), m in zip(closed.items(), "*DP", strict=True):
        ax.plot(z.real, z.imag, m, ms=9, label=f"closed: {name}")
    ax.axvline(0, color="k", lw=0.8)
    ax.axhline(0, color="k", lw=0.5)
    ax.set(title="Poles of the linearized default arm", xlabel="Re s [1/s]", ylabel="Im s [1/s]")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path / "poles.png", dpi=120)
    plt.close(fig)

    # 3. Step responses of the nonlinear arm. One compilation per controller structure.
    @eqx.filter_jit
    def run(controller, q0):
        return sj.simulate(p, controller, q0, jnp.zeros(2), t1=t1, dt=dt, save_every=save_every)

    designs = {"pole placement": dict(poles=POLES), "LQR": dict(Q=Q_LQR, R=R_LQR)}
    runs = []
    fig, axes = plt.subplots(len(steps), 2, figsize=(11, 3.6 * len(steps)), squeeze=False)
    for row, step in enumerate(steps):
        r = jnp.array([step, -step])
        q_d = q_op + r
        for name, kw in designs.items():
            for observer in (False, True):
                c = sj.StateFeedback.design(p, q_d, q_op=q_op, observer=observer, **kw)
                tr = run(c, q_op)
                t, q = np.asarray(tr.t), np.asarray(tr.q)
                lin_pred = _linear_step(c.lin, c.F, c.S_D, r, tr.t) + np.asarray(q_op)
                label = f"{name}, {'observer' if observer else 'full state'}"
                ls = "--" if observer else "-"
                for j in range(2):
                    axes[row, j].plot(t, q[:, j], ls, label=label)
                    if observer:
                        axes[row, j].plot(t, lin_pred[:, j], ":", color="k", lw=1)
                run_info = dict(
                    design=name,
                    observer=observer,
                    step_rad=step,
                    settling_2pct_s=settling_time(t, q - np.asarray(q_d), np.asarray(r)),
                    overshoot_pct=float(100 * np.max((q - np.asarray(q_op)) / np.asarray(r) - 1)),
                    final_error_rad=float(np.abs(q[-1] - np.asarray(q_d)).max()),
                    max_dev_from_linear_rad=float(np.abs(q - lin_pred).max()),
                    max_torque_Nm=float(np.abs(np.asarray(tr.tau)).max()),
                    diverged=bool(tr.diverged),
                )
                if observer:
                    run_info["max_velocity_estimate_error"] = float(np.abs(np.asarray(tr.z[:, 2:] - tr.qd)).max())
                runs.append(run_info)
        for j in range(2):
            axes[row, j].axhline(float(q_d[j]), color="grey", lw=0.8)
            axes[row, j].set(
                title=f"theta{j + 1}: step {'+' if j == 0 else '-'}{step} rad (dotted: linear prediction)",
                xlabel="t [s]",
                ylabel=f"theta{j + 1} [rad]",
            )
            axes[row, j].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path / "step_responses.png", dpi=120)
    plt.close(fig)

    result = dict(
        figures=[str(path / f) for f in ("poles.png", "step_responses.png")],
        q_op=np.asarray(q_op).tolist(),
        open_loop_poles={k: _pairs(v) for k, v in open_loop.items()},
        closed_loop_poles={k: _pairs(v) for k, v in closed.items()},
        F_pole_placement=np.asarray(F_pp).tolist(),
        F_lqr=np.asarray(F_lqr).tolist(),
        L_observer=np.asarray(L).tolist(),
        lqr_riccati_residual_rel=riccati_residual,
        spec_vs_exact_jacobian_rel=spec_vs_exact,
        runs=runs,
        settings=dict(
            t1=t1,
            dt=dt,
            poles=POLES.tolist(),
            Q=np.diag(Q_LQR).tolist(),
            R=np.diag(R_LQR).tolist(),
            observer_poles=[-30.0] * 4,
        ),
    )
    write_json(path / "state_feedback.json", result)

    print("open-loop poles:")
    for k, v in open_loop.items():
        print(f"  {k:32s} " + "  ".join(f"{z:.3g}" for z in np.sort_complex(v)))
    print(
        f"LQR Riccati residual (relative): {riccati_residual:.1e}; "
        f"notes' vs exact A at the equilibrium: {spec_vs_exact:.1e}"
    )
    print(
        f"{'design':16s} {'measured':10s} {'step':>5s} {'settle [s]':>10s} {'overshoot %':>11s} "
        f"{'final err':>10s} {'vs linear':>10s}"
    )
    for r_ in runs:
        print(
            f"{r_['design']:16s} {'q' if r_['observer'] else 'q, qd':10s} {r_['step_rad']:5.2f} "
            f"{r_['settling_2pct_s']:10.3f} {r_['overshoot_pct']:11.2f} "
            f"{r_['final_error_rad']:10.2e} {r_['max_dev_from_linear_rad']:10.2e}"
        )
    print(f"figures in {path}")
    return result


if __name__ == "__main__":
    cli(main)
