"""Resolved acceleration control of the tip, inside the workspace and at its outer boundary,
where damped least squares (DLS) replaces the inverse Jacobian.

    python experiments/control_task_space.py [--quick] [--out DIR]

Cases (exact model, task gains Kp = 100 1/s^2, Kd = 20 1/s, a 1-2 cm initial tip error):

- an interior circle and an interior straight line (quintic timing): exact tracking;
- a circle tangent to the outer boundary |p| = l1 + l2 (the singular line theta2 = 0 is
  reached once per revolution): DLS becomes active near the touching point;
- a circle that leaves the workspace by 2 cm, and a radial line that ends 5 cm outside it,
  with DLS off (dls_threshold = 0: the plain inverse), the default threshold 0.05 and a wider
  threshold 0.2 (|sin theta2| below it switches DLS on).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import cli, draw_arm, draw_reach, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402

KP, KD = np.array([100.0, 100.0]), np.array([20.0, 20.0])
DQ0 = np.array([0.02, -0.03])  # initial joint offset from the reference's IK (rad)
ANG = 0.5  # direction (rad) of the boundary cases
ARM = dict(label="arm", time_format="{:.2f} s")  # how the arm snapshots are drawn


class TipPath(sj.TaskReference):
    """A `TaskCircle` or a `TaskLine`, picked by `use_line`: with one reference type, every
    case shares one compiled simulation (compiling dominates these short runs)."""

    circle: sj.TaskCircle
    line: sj.TaskLine
    use_line: jax.Array

    def __call__(self, t):
        c, ln = self.circle(t), self.line(t)
        return jax.tree.map(lambda u, v: jnp.where(self.use_line, v, u), c, ln)


def _path(ref) -> TipPath:
    dummy_c = sj.TaskCircle(center=np.array([0.3, 0.2]), radius=0.1, omega=1.0)
    dummy_l = sj.TaskLine(p0=np.array([0.3, 0.2]), p1=np.array([0.4, 0.2]), T=1.0)
    if isinstance(ref, sj.TaskLine):
        return TipPath(dummy_c, ref, jnp.asarray(True))
    return TipPath(ref, dummy_l, jnp.asarray(False))


def cases(reach: float) -> dict:
    """name -> (reference, dls_threshold)."""
    u = np.array([np.cos(ANG), np.sin(ANG)])
    rad = 0.15

    def boundary_circle(R):  # outermost point at distance R from the base, starting innermost
        return sj.TaskCircle(center=(R - rad) * u, radius=rad, omega=2.0, phase=ANG + np.pi)

    out_line = sj.TaskLine(p0=0.3 * u, p1=(reach + 0.05) * u, T=1.5)
    return {
        "interior circle": (sj.TaskCircle(center=np.array([0.3, 0.25]), radius=0.12, omega=2.0), 0.05),
        "interior line": (sj.TaskLine(p0=np.array([0.15, 0.45]), p1=np.array([0.5, -0.15]), T=2.0), 0.05),
        "tangent circle": (boundary_circle(reach), 0.05),
        "circle 2 cm outside, DLS off": (boundary_circle(reach + 0.02), 0.0),
        "circle 2 cm outside, DLS 0.05": (boundary_circle(reach + 0.02), 0.05),
        "circle 2 cm outside, DLS 0.2": (boundary_circle(reach + 0.02), 0.2),
        "line to 5 cm outside, DLS off": (out_line, 0.0),
        "line to 5 cm outside, DLS 0.05": (out_line, 0.05),
    }


def _workspace(ax, p):
    draw_reach(ax, p, inner=True, lw=0.6, n=400)
    ax.set_aspect("equal")
    ax.set(xlabel="x [m]", ylabel="y [m]")
    ax.grid(alpha=0.3)


def _shade(ax, t, active, **kw):
    """Shade the intervals where `active` is true."""
    a = np.concatenate([[False], np.asarray(active, bool), [False]])
    starts, ends = np.nonzero(np.diff(a.astype(int)) == 1)[0], np.nonzero(np.diff(a.astype(int)) == -1)[0]
    for k, (s, e) in enumerate(zip(starts, ends, strict=True)):
        ax.axvspan(t[s], t[min(e, len(t) - 1)], label=kw.pop("label", None) if k == 0 else None, **kw)


def main(quick: bool = False, out: str | None = None) -> dict:
    p = sj.default_arm()
    a = sj.base_parameters(p)
    reach = float(p.l1 + p.l2)
    path = out_dir("control_task_space", out)
    t1, dt, save_every = (3.2, 1e-3, 4) if quick else (2 * np.pi, 1e-3, 2)

    @eqx.filter_jit
    def run(ctrl):
        # start on the elbow-up IK of the reference's first point, offset by DQ0 in the joints
        r0 = ctrl.reference(0.0)
        q_ik, _ = sj.inverse_kinematics(p, r0.p, 1.0)
        qd0 = jnp.linalg.solve(sj.jacobian(p, q_ik), r0.pd)
        tr = sj.simulate(p, ctrl, q_ik + jnp.asarray(DQ0), qd0, t1=t1, dt=dt, save_every=save_every)
        tip = jax.vmap(lambda q: sj.forward_kinematics(p, q))(tr.q)
        ref_p = jax.vmap(lambda s: ctrl.reference(s).p)(tr.t)
        return tr, tip, ref_p

    runs, rows = {}, []
    for name, (ref, thr) in cases(reach).items():
        ctrl = sj.ResolvedAcceleration(_path(ref), p, a, Kp=KP, Kd=KD, dls_threshold=thr)
        tr, tip, ref_p = jax.tree.map(np.asarray, run(ctrl))  # numpy from here
        t = np.asarray(tr.t)
        ep = np.linalg.norm(np.asarray(tr.info["e_p"]), axis=1)
        dls = np.asarray(tr.info["dls_active"])
        late = t >= 1.0
        s2 = np.sign(np.sin(np.asarray(tr.q[:, 1])))
        runs[name] = dict(tr=tr, tip=np.asarray(tip), ref_p=np.asarray(ref_p), ep=ep, dls=dls, thr=thr)
        rows.append(
            dict(
                case=name,
                dls_threshold=thr,
                diverged=bool(tr.diverged),
                initial_tip_error_m=float(ep[0]),
                max_tip_error_after_1s_m=float(ep[late].max()),
                final_tip_error_m=float(ep[-1]),
                dls_active_fraction=float(dls.mean()),
                min_manipulability_m2=float(np.asarray(tr.info["manipulability"]).min()),
                max_abs_torque_Nm=float(np.abs(np.asarray(tr.tau)).max()),
                elbow_branch_changes=int(np.count_nonzero(np.diff(s2[s2 != 0]))),
            )
        )

    # ---- figures
    fig, axes = plt.subplots(1, 3, figsize=(17, 6))
    ax = axes[0]
    for name, c in (("interior circle", "tab:blue"), ("interior line", "tab:green")):
        r = runs[name]
        ax.plot(r["ref_p"][:, 0], r["ref_p"][:, 1], "k--", lw=1)
        ax.plot(r["tip"][:, 0], r["tip"][:, 1], color=c, lw=1.5, label=f"{name}: tip")
        idx = [int(round(v / (dt * save_every))) for v in (0.0, 0.75, 1.5)]
        draw_arm(ax, p, np.asarray(r["tr"].q)[idx], np.asarray(r["tr"].t)[idx], color=c, **ARM)
    ax.plot([], [], "k--", lw=1, label="references")
    _workspace(ax, p)
    ax.set(xlim=(-0.15, 0.75), ylim=(-0.4, 0.6))
    ax.set_title("Interior paths: tip vs reference")
    ax.legend(fontsize=8, loc="lower left")
    ax = axes[1]
    r = runs["tangent circle"]
    ax.plot(r["ref_p"][:, 0], r["ref_p"][:, 1], "k--", lw=1, label="reference")
    ax.plot(r["tip"][:, 0], r["tip"][:, 1], color="tab:blue", lw=1.5, label="tip")
    ax.plot(r["tip"][r["dls"], 0], r["tip"][r["dls"], 1], "r.", ms=5, label="DLS active")
    dt_s = dt * save_every
    t_touch = np.pi / 2  # the reference is outermost at omega t = pi, omega = 2
    snaps = [0.0, t_touch - 0.25, t_touch + 0.25]
    idx = [min(int(round(s / dt_s)), len(r["tip"]) - 1) for s in snaps]
    draw_arm(ax, p, np.asarray(r["tr"].q)[idx], np.asarray(r["tr"].t)[idx], color="tab:blue", **ARM)
    _workspace(ax, p)
    ax.set(xlim=(-0.05, 0.75), ylim=(-0.15, 0.6))
    ax.set_title("Circle tangent to the outer boundary\n(the elbow passes theta2 = 0 and changes branch)", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    ax = axes[2]
    r = runs["circle 2 cm outside, DLS 0.05"]
    ax.plot(r["ref_p"][:, 0], r["ref_p"][:, 1], "k--", lw=1, label="reference (leaves the workspace)")
    for name, c in (
        ("circle 2 cm outside, DLS 0.05", "tab:blue"),
        ("circle 2 cm outside, DLS 0.2", "tab:green"),
        ("circle 2 cm outside, DLS off", "tab:red"),
    ):
        rr = runs[name]
        lost = np.nonzero(rr["ep"] > 0.1)[0]  # the plain inverse loses the path at the boundary
        n = lost[0] if lost.size else len(rr["tip"])
        suffix = " (diverges at x)" if rr["tr"].diverged else ""
        ax.plot(rr["tip"][:n, 0], rr["tip"][:n, 1], color=c, lw=1.2, label=f"tip, {name.split(', ')[1]}{suffix}")
        if rr["tr"].diverged:
            ax.plot(*rr["tip"][n - 1], "x", color=c, ms=10, mew=2)
    _workspace(ax, p)
    ax.set(xlim=(0.2, 0.8), ylim=(0.0, 0.55))
    ax.set_title("Circle 2 cm outside the workspace: tip paths", fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path / "tip_paths.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(13, 8), sharex=True)
    groups = [
        ("interior paths", ("interior circle", "interior line")),
        ("tangent circle", ("tangent circle",)),
        ("circle 2 cm outside", [n for n in runs if n.startswith("circle 2 cm")]),
        ("line to 5 cm outside", [n for n in runs if n.startswith("line to")]),
    ]
    for ax, (title, names) in zip(axes.ravel(), groups, strict=True):
        for name in names:
            r = runs[name]
            t = np.asarray(r["tr"].t)
            ok = np.isfinite(r["ep"]) & (r["ep"] < 10)
            (line,) = ax.semilogy(t[ok], np.maximum(r["ep"][ok], 1e-15), label=name)
            if r["dls"].any() and len(names) <= 2:
                _shade(ax, t, r["dls"], color=line.get_color(), alpha=0.15, label=f"DLS active ({name})")
        ax.set(title=f"tip error |p - p_d|: {title}", ylabel="|e_p| [m]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path / "task_errors.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    for name in [n for n in runs if n.startswith("circle 2 cm")] + ["tangent circle"]:
        r = runs[name]
        t = np.asarray(r["tr"].t)
        tau = np.abs(np.asarray(r["tr"].tau)).max(axis=1)
        axes[0].semilogy(t, np.maximum(tau, 1e-6), label=name)
        axes[1].plot(t, np.asarray(r["tr"].info["manipulability"]), label=name)
    axes[0].set(title="max |tau_i| (both joints)", xlabel="t [s]", ylabel="|tau| [N m]")
    axes[1].axhline(0.05 * float(p.l1 * p.l2), color="k", ls=":", lw=1, label="DLS threshold 0.05 l1 l2")
    axes[1].axhline(0.2 * float(p.l1 * p.l2), color="k", ls="--", lw=1, label="DLS threshold 0.2 l1 l2")
    axes[1].set(title="manipulability w = |det J|", xlabel="t [s]", ylabel="w [m^2]", ylim=(0, 0.13))
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path / "torques_manipulability.png", dpi=120)
    plt.close(fig)

    figures = ["tip_paths.png", "task_errors.png", "torques_manipulability.png"]
    result = dict(
        figures=[str(path / f) for f in figures],
        runs=rows,
        settings=dict(t1=float(t1), dt=dt, Kp=KP.tolist(), Kd=KD.tolist(), dq0=DQ0.tolist(), reach_m=reach),
    )
    write_json(path / "control_task_space.json", result)

    print(
        f"{'case':32s} {'div':>4s} {'|e_p|(0)':>9s} {'max|e_p| t>1s':>13s} {'final':>9s} "
        f"{'DLS on':>7s} {'min w':>8s} {'max|tau|':>9s} {'flips':>5s}"
    )
    for r in rows:
        print(
            f"{r['case']:32s} {'yes' if r['diverged'] else 'no':>4s} {r['initial_tip_error_m']:9.1e} "
            f"{r['max_tip_error_after_1s_m']:13.2e} {r['final_tip_error_m']:9.2e} {r['dls_active_fraction']:7.1%} "
            f"{r['min_manipulability_m2']:8.1e} {r['max_abs_torque_Nm']:9.3g} {r['elbow_branch_changes']:5d}"
        )
    print(f"(flips: changes of elbow branch, sign of sin theta2) figures in {path}")
    return result


if __name__ == "__main__":
    cli(main)
