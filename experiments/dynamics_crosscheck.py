"""The largest disagreement between the four derivations of the dynamics, Pinocchio and
MuJoCo, over random arms and states (float64).

    python experiments/dynamics_crosscheck.py [--quick] [--out DIR]

For each pair of routes it reports max over samples of |tau_a - tau_b| / max(|tau_b|), and
the same for M(q) and the bias torques C qd + g.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import numpy as np  # noqa: E402
from _common import cli, out_dir, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.references import mujoco_terms, pinocchio_terms  # noqa: E402


def _rel(a, b) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@jax.jit
@jax.vmap
def _ours(p, q, qd, qdd):
    z = 0 * qdd
    out = {m: sj.inverse_dynamics(p, q, qd, qdd, method=m) for m in sj.METHODS}
    out["M"] = sj.mass_matrix(p, q)
    out["bias"] = {m: sj.inverse_dynamics(p, q, qd, z, method=m) - sj.friction_torque(p, qd) for m in sj.METHODS}
    return out


def main(quick: bool = False, out: str | None = None) -> dict:
    n = 20 if quick else 1000
    path = out_dir("dynamics_crosscheck", out)
    P = sj.random_arm(jax.random.key(2024), (n,))
    rng = np.random.default_rng(2024)
    q = rng.uniform(-np.pi, np.pi, (n, 2))
    qd = rng.uniform(-5, 5, (n, 2))
    qdd = rng.uniform(-20, 20, (n, 2))
    ours = jax.tree.map(np.asarray, _ours(P, q, qd, qdd))

    tau = {m: ours[m] for m in sj.METHODS}
    mass = {"closed_form": ours["M"]}
    bias = dict(ours["bias"])
    tau["pinocchio"], tau["mujoco"] = np.zeros((n, 2)), np.zeros((n, 2))
    mass["pinocchio"], mass["mujoco"] = np.zeros((n, 2, 2)), np.zeros((n, 2, 2))
    bias["pinocchio"], bias["mujoco"] = np.zeros((n, 2)), np.zeros((n, 2))
    for i, p in enumerate(sj.unstack_params(P)):
        pin_t = pinocchio_terms(p, q[i], qd[i], qdd[i])
        pin_b = pinocchio_terms(p, q[i], qd[i], 0 * qdd[i])
        mj = mujoco_terms(p, q[i], qd[i], qdd[i])
        D = np.array([float(p.D1), float(p.D2)])
        tau["pinocchio"][i], mass["pinocchio"][i] = pin_t["tau"], pin_t["M"]
        bias["pinocchio"][i] = pin_b["tau"] - D * qd[i]
        tau["mujoco"][i], mass["mujoco"][i], bias["mujoco"][i] = mj["tau"], mj["M"], mj["bias"]

    def table(d):
        return {f"{a} vs {b}": max(_rel(d[a][i], d[b][i]) for i in range(n)) for a, b in itertools.combinations(d, 2)}

    result = dict(n_samples=n, tau=table(tau), M=table(mass), bias=table(bias))
    for name in ("tau", "M", "bias"):
        print(f"\n{name}: max relative disagreement over {n} random arms and states")
        for pair, v in result[name].items():
            print(f"  {pair:<32} {v:.2e}")
    worst = max(v for k in ("tau", "M", "bias") for v in result[k].values())
    result["worst"] = worst
    print(f"\nworst disagreement: {worst:.2e}")
    write_json(path / "dynamics_crosscheck.json", result)
    return result


if __name__ == "__main__":
    cli(main)
