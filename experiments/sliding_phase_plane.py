"""Phase plane of the notes' second-order sliding-mode example
(`scarajax.control.sliding_example.SecondOrderSlidingExample`).

    python experiments/sliding_phase_plane.py [--quick] [--out DIR]

x1' = x2, x2' = a x2 - phi x1, phi = +k in region I (sigma = x1 S > 0, an unstable focus),
-k in region II (sigma < 0, a saddle), S = alpha x1 + x2. With 0 < alpha < |lambda_s| (the
saddle's stable eigenvalue) every trajectory reaches the switching line S = 0 and slides
along it to the origin as x1' = -alpha x1. Shown: trajectories from several initial states,
the boundaries S = 0 and x1 = 0 with the regions shaded, the saddle's eigenvectors, a
fixed-gain (unswitched, phi = +k) trajectory for contrast, a line steeper than the stable
eigenvector (alpha > |lambda_s|, no sliding), and the boundary-layer version.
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
from _common import cli, out_dir, write_json  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

import scarajax as sj  # noqa: E402

A, K, ALPHA = 1.0, 4.0, 0.8
PHI = 0.1  # boundary layer (1/s), the sector |S| < PHI |x1|
BOX = 2.5


def initial_states(n: int) -> np.ndarray:
    th = np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.3
    return 1.0 * np.stack([np.cos(th), np.sin(th)], 1)


def _regions(ax, ex, lim):
    g = np.linspace(-lim, lim, 401)
    X1, X2 = np.meshgrid(g, g)
    R = np.asarray(ex.region(jnp.stack([X1, X2], -1)))
    cmap = ListedColormap(["#f4cccc", "#ffffff", "#cfe2f3"])  # II, boundary, I
    ax.pcolormesh(X1, X2, R, cmap=cmap, vmin=-1, vmax=1, shading="auto", alpha=0.8, rasterized=True)
    x = np.array([-lim, lim])
    ax.plot(x, -float(ex.alpha) * x, "k-", lw=1.5, label=f"switching line S = 0 (x2 = -{float(ex.alpha):g} x1)")
    ax.axvline(0, color="k", ls=":", lw=1.2, label="x1 = 0 (sigma = 0)")
    e = ex.eigen()
    for v, ls, name in ((e.v_stable, "--", "stable"), (e.v_unstable, "-.", "unstable")):
        v = np.asarray(v) / np.linalg.norm(np.asarray(v))
        lam = float(e.lambda_stable if name == "stable" else e.lambda_unstable)
        ax.plot(
            [-3 * v[0], 3 * v[0]],
            [-3 * v[1], 3 * v[1]],
            ls,
            color="tab:purple",
            lw=1.2,
            label=f"saddle (region II) {name} eigenvector, lambda = {lam:.2f}",
        )
    for sgn in (1, -1):  # region I above the line for x1 > 0, region II between the line and x1 = 0
        ax.text(sgn * 0.6 * lim, sgn * 0.55 * lim, "I", fontsize=16, weight="bold", ha="center", va="center")
        ax.text(sgn * 0.3 * lim, -sgn * 0.9 * lim, "II", fontsize=16, weight="bold", ha="center", va="center")
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), xlabel="x1 [-]", ylabel="x2 = dx1/dt [1/s]")
    ax.set_aspect("equal")


def main(quick: bool = False, out: str | None = None) -> dict:
    path = out_dir("sliding_phase_plane", out)
    t1, dt = (8.0, 1e-3) if quick else (15.0, 1e-3)
    n0 = 8 if quick else 12
    ex = sj.SecondOrderSlidingExample(A, K, ALPHA)
    steep = sj.SecondOrderSlidingExample(A, K, 2.0)  # alpha > |lambda_s| = 1.56: no sliding
    smooth = sj.SecondOrderSlidingExample(A, K, ALPHA, boundary_layer=PHI)
    x0s = jnp.asarray(initial_states(n0))

    @eqx.filter_jit
    def switched(e, x0):  # one compilation for every example (its parameters are leaves)
        return jax.vmap(lambda x: e.simulate_phase(x, t1=t1, dt=dt))(x0)

    @eqx.filter_jit
    def fixed_gain(e, x0, gains):
        return jax.vmap(lambda x, g: e.simulate_phase(x, t1=3.0, dt=dt, gain=g))(x0, gains)

    def batch(e, gains=None):
        out = switched(e, x0s) if gains is None else fixed_gain(e, x0s[: len(gains)], jnp.asarray(gains))
        return jax.tree.map(np.asarray, out)

    sw = batch(ex)
    sm = batch(smooth)
    st = batch(steep)
    fixed = batch(ex, gains=[K, -K])  # phi = +k (focus) and -k (saddle), not switched

    t = np.asarray(sw.t[0])
    x, S = np.asarray(sw.x), np.asarray(sw.S)
    eig = ex.eigen()
    runs = []
    for i in range(n0):
        # reached: |S| within a few steps' worth of |dS/dt| ~ (k + alpha (alpha + a)) |x1| (the
        # fixed-step state may approach the line from one side without ever crossing it)
        near = np.abs(S[i]) <= 3 * dt * (K + ALPHA * (ALPHA + A)) * np.abs(x[i, :, 0])
        r = int(np.argmax(near)) if near.any() else len(t) - 1
        x1 = x[i, r:, 0]
        on = np.abs(x1) > 1e-9
        slope = np.polyfit(t[r:][on], np.log(np.abs(x1[on])), 1)[0] if on.sum() > 10 else float("nan")
        runs.append(
            dict(
                x0=np.asarray(x0s[i]).tolist(),
                reach_time_s=float(t[r]),
                max_abs_S_over_x1_after_reach=float(np.max(np.abs(S[i, r:][on] / x1[on]))),
                decay_rate_on_line=float(-slope),
                final_norm=float(np.linalg.norm(x[i, -1])),
            )
        )
    xs_sm, S_sm = np.asarray(sm.x), np.asarray(sm.S)
    in_layer = np.abs(S_sm) <= PHI * np.abs(xs_sm[..., 0]) + 1e-12
    layer_entry = [int(np.argmax(v)) for v in in_layer]
    stays = all(bool(np.all(v[k:])) for v, k in zip(in_layer, layer_entry, strict=True))
    st_cross = [int(np.count_nonzero(np.diff(np.sign(v)))) for v in np.asarray(st.S)]
    st_norm = np.linalg.norm(np.asarray(st.x), axis=-1)
    steep_growth = float(np.max(st_norm[:, -1] / st_norm[:, 0]))

    # ---- figures
    fig, axes = plt.subplots(1, 2, figsize=(15, 8.3))
    ax = axes[0]
    _regions(ax, ex, BOX)
    for i in range(n0):
        ax.plot(x[i, :, 0], x[i, :, 1], color="tab:blue", lw=1.2, label="switched trajectories" if i == 0 else None)
        ax.plot(*x[i, 0], "o", color="tab:blue", ms=4)
    xf = np.asarray(fixed.x[0])
    keep = np.all(np.abs(xf) < BOX * 1.5, axis=1)
    ax.plot(xf[keep, 0], xf[keep, 1], color="tab:red", lw=1.5, label="fixed gain phi = +k (unstable focus)")
    ax.plot(*xf[0], "o", color="tab:red", ms=5)
    ax.set_title(
        f"Switched gain phi = +-{K:g}, a = {A:g}, alpha = {ALPHA:g} < |lambda_s| = {float(ex.max_alpha()):.2f}\n"
        "region I (blue, phi = +k): unstable focus; region II (red, phi = -k): saddle",
        fontsize=10,
    )
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    ax = axes[1]
    _regions(ax, steep, BOX)
    xs = np.asarray(st.x)
    for i in range(n0):
        ax.plot(xs[i, :, 0], xs[i, :, 1], color="tab:green", lw=1.0, label="switched, steep line" if i == 0 else None)
        ax.plot(*xs[i, 0], "o", color="tab:green", ms=4)
    ax.set_title(
        f"Steep line: alpha = {float(steep.alpha):g} > |lambda_s| = {float(steep.max_alpha()):.2f}: "
        f"the state crosses S = 0, no sliding\n|x| grows by {steep_growth:.1f}x over {t1:g} s",
        fontsize=10,
    )
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    fig.tight_layout()
    fig.savefig(path / "phase_plane.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    i = 0
    for e_run, name, c in (
        (sw, "sgn (pure switching)", "tab:blue"),
        (sm, f"sector boundary layer phi = {PHI}", "tab:orange"),
    ):
        xx = np.asarray(e_run.x[i])
        axes[0].semilogy(t, np.linalg.norm(xx, axis=1), color=c, label=name)
        axes[1].plot(t, np.asarray(e_run.S[i]) / np.where(xx[:, 0] == 0, np.nan, xx[:, 0]), color=c, lw=0.8, label=name)
    axes[0].semilogy(t, np.linalg.norm(x[i, 0]) * np.exp(-ALPHA * t), "k:", label="exp(-alpha t) (sliding rate)")
    axes[0].set(title=f"|x(t)| from x0 = {np.round(np.asarray(x0s[i]), 2).tolist()}", xlabel="t [s]", ylabel="|x| [-]")
    axes[1].axhline(PHI, color="tab:orange", ls="--", lw=0.8)
    axes[1].axhline(-PHI, color="tab:orange", ls="--", lw=0.8, label="layer edge S/x1 = +-phi")
    axes[1].set(title="S / x1 (0 on the line)", xlabel="t [s]", ylabel="S / x1 [1/s]", ylim=(-0.3, 0.3))
    r = int(runs[i]["reach_time_s"] / dt)
    w = slice(r, r + 40)
    axes[2].plot(t[w], S[i, w] / x[i, w, 0], ".-", color="tab:blue", label="sgn: S/x1 at every step")
    axes[2].set(title=f"chattering after reaching the line (dt = {dt:g} s)", xlabel="t [s]", ylabel="S / x1 [1/s]")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path / "sliding_time.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 9))
    _regions(ax, ex, BOX)
    for i in range(n0):
        ax.plot(
            xs_sm[i, :, 0],
            xs_sm[i, :, 1],
            color="tab:orange",
            lw=1.2,
            label="boundary-layer trajectories" if i == 0 else None,
        )
    xx = np.array([-BOX, BOX])
    for sgn in (-1, 1):
        ax.plot(
            xx,
            -(ALPHA + sgn * PHI) * xx,
            color="tab:orange",
            ls="--",
            lw=0.8,
            label="layer edges x2 = -(alpha +- phi) x1" if sgn < 0 else None,
        )
    ax.set_title(f"Smooth (sector boundary layer phi = {PHI}) version: u = -(k / phi) S inside the layer", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    fig.tight_layout()
    fig.savefig(path / "phase_plane_boundary_layer.png", dpi=120)
    plt.close(fig)

    fixed_growth = np.linalg.norm(np.asarray(fixed.x)[:, -1], axis=1) / np.linalg.norm(
        np.asarray(fixed.x)[:, 0], axis=1
    )
    figures = ["phase_plane.png", "sliding_time.png", "phase_plane_boundary_layer.png"]
    result = dict(
        figures=[str(path / f) for f in figures],
        a=A,
        k=K,
        alpha=ALPHA,
        eigenvalues_region_I=[[float(z.real), float(z.imag)] for z in np.asarray(eig.region_I)],
        eigenvalues_region_II=[float(z.real) for z in np.asarray(eig.region_II)],
        lambda_stable=float(eig.lambda_stable),
        max_alpha_for_sliding=float(ex.max_alpha()),
        sliding_condition=bool(ex.sliding_condition()),
        runs=runs,
        worst_final_norm=max(r_["final_norm"] for r_ in runs),
        boundary_layer=dict(
            phi=PHI,
            stays_in_layer_after_entry=stays,
            worst_final_norm=float(np.linalg.norm(xs_sm[:, -1], axis=1).max()),
        ),
        steep_line=dict(
            alpha=float(steep.alpha),
            sliding_condition=bool(steep.sliding_condition()),
            line_crossings_per_run=st_cross,
            worst_final_norm=float(np.linalg.norm(np.asarray(st.x)[:, -1], axis=1).max()),
            max_growth_final_over_initial=steep_growth,
        ),
        fixed_gain_growth_over_3s={"+k (focus)": float(fixed_growth[0]), "-k (saddle)": float(fixed_growth[1])},
        settings=dict(t1=t1, dt=dt, n_initial_states=n0),
    )
    write_json(path / "sliding_phase_plane.json", result)

    z = np.asarray(eig.region_I)
    print(
        f"a = {A:g}, k = {K:g}: region I eigenvalues {z[0]:.3f}, {z[1]:.3f} (unstable focus); region II "
        f"{float(eig.region_II[0].real):.3f}, {float(eig.region_II[1].real):.3f} (saddle)"
    )
    print(
        f"alpha = {ALPHA:g} < |lambda_s| = {float(ex.max_alpha()):.3f}: "
        f"sliding condition {bool(ex.sliding_condition())}"
    )
    print(f"{'x0':>16s} {'reach [s]':>9s} {'max|S/x1| after':>15s} {'rate on line':>12s} {'|x(t1)|':>9s}")
    for r_ in runs:
        x0 = "[" + ", ".join(f"{v:+.2f}" for v in r_["x0"]) + "]"
        print(
            f"{x0:>16s} {r_['reach_time_s']:9.3f} {r_['max_abs_S_over_x1_after_reach']:15.1e} "
            f"{r_['decay_rate_on_line']:12.4f} {r_['final_norm']:9.1e}"
        )
    print(
        f"boundary layer phi = {PHI}: stays in the sector after entry: {stays}; worst |x(t1)| "
        f"{result['boundary_layer']['worst_final_norm']:.1e}"
    )
    print(
        f"steep line alpha = 2 (no sliding): crossings of S = 0 per run {st_cross}; |x(t1)| / |x0| up to "
        f"{steep_growth:.1f}"
    )
    print(
        f"fixed gain, |x(3 s)| / |x0|: +k {fixed_growth[0]:.1f}, -k {fixed_growth[1]:.1f} (both unstable); "
        f"figures in {path}"
    )
    return result


if __name__ == "__main__":
    cli(main)
