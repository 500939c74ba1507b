"""Kinematics figures: the workspace, the det J map with the singular lines, and both inverse
kinematics branches drawn on the arm.

    python experiments/kinematics.py [--quick] [--out DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import cli, draw_reach, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402


def main(quick: bool = False, out: str | None = None) -> dict:
    p = sj.default_arm()
    path = out_dir("kinematics", out)
    n = 60 if quick else 300

    # 1. Workspace: the tip over a joint grid, coloured by manipulability |det J|.
    q1, q2 = np.meshgrid(np.linspace(-np.pi, np.pi, n), np.linspace(-np.pi, np.pi, n))
    Q = jnp.stack([q1.ravel(), q2.ravel()], 1)
    tips = jax.vmap(lambda q: sj.forward_kinematics(p, q))(Q)
    w = jax.vmap(lambda q: sj.manipulability(p, q))(Q)
    l1, l2 = float(p.l1), float(p.l2)
    fig, ax = plt.subplots(figsize=(6, 6))
    sc = ax.scatter(tips[:, 0], tips[:, 1], c=w, s=2, cmap="viridis")
    draw_reach(ax, p, inner=True)
    ax.set_aspect("equal")
    ax.set(title="Workspace: |l1-l2| <= L <= l1+l2, colour = |det J|", xlabel="x [m]", ylabel="y [m]")
    fig.colorbar(sc, ax=ax, label="manipulability |det J| [m^2]")
    fig.savefig(path / "workspace.png", dpi=120)
    plt.close(fig)

    # 2. det J over joint space, with the singular lines theta2 = 0, +-pi.
    det = jax.vmap(lambda q: sj.jacobian_det(p, q))(Q).reshape(q1.shape)
    fig, ax = plt.subplots(figsize=(6.5, 5))
    im = ax.contourf(q1, q2, det, 30, cmap="RdBu_r")
    for v in (0.0, np.pi, -np.pi):
        ax.axhline(v, color="k", lw=2)
    ax.set(
        title="det J = l1 l2 sin(theta2); singular lines theta2 = 0, +-pi", xlabel="theta1 [rad]", ylabel="theta2 [rad]"
    )
    fig.colorbar(im, ax=ax, label="det J [m^2]")
    fig.savefig(path / "detJ_map.png", dpi=120)
    plt.close(fig)

    # 3. Both IK branches for a few targets, drawn on the arm.
    targets = np.array([[0.5, 0.3], [-0.2, 0.45], [0.3, -0.35], [0.62, 0.0]])
    fig, ax = plt.subplots(figsize=(6, 6))
    errors = []
    for xy in targets:
        for elbow, colour in ((1, "tab:blue"), (-1, "tab:orange")):
            q, _ = sj.inverse_kinematics(p, xy, elbow)
            P = np.asarray(sj.joint_positions(p, q))
            errors.append(float(np.linalg.norm(P[-1] - xy)))
            ax.plot(
                P[:, 0],
                P[:, 1],
                "-o",
                color=colour,
                lw=2,
                ms=4,
                label=f"elbow={elbow:+d} (theta2 {'>=' if elbow > 0 else '<='} 0)",
            )
        ax.plot(*xy, "kx", ms=10)
    handles, labels = ax.get_legend_handles_labels()
    ax.legend(handles[:2], labels[:2], loc="lower left")
    draw_reach(ax, p, lw=0.5)
    ax.set_aspect("equal")
    ax.set(title="Inverse kinematics: both elbow branches", xlabel="x [m]", ylabel="y [m]")
    fig.savefig(path / "ik_branches.png", dpi=120)
    plt.close(fig)

    result = dict(
        figures=[str(path / f) for f in ("workspace.png", "detJ_map.png", "ik_branches.png")],
        max_ik_tip_error_m=max(errors),
        reach=[abs(l1 - l2), l1 + l2],
    )
    write_json(path / "kinematics.json", result)
    print(f"max IK tip error over {len(errors)} solutions: {max(errors):.3e} m")
    print(f"figures in {path}")
    return result


if __name__ == "__main__":
    cli(main)
