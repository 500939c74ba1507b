"""Where the gradient through rollouts wins: a tuning study across the number of parameters.

    python experiments/tuning_study.py [--quick] [--out DIR] [--only ct_full,adaptive] [--seeds N]
        [--methods lbfgs,lbfgs_bounded]

Four problems on the default arm, each tuned on the same B training arms (+-20 % on every
physical parameter, up to 0.5 kg of payload, drawn per seed) and judged on held-out arms drawn
with the same uncertainty (another key):

- `ct_diag` (4 parameters): computed torque, diagonal Kp, Kd, the model 10 % off, a quintic
  move and its settling (ISE + 1e-6 effort + 10 overshoot^2, torque limits (80, 40) N m);
- `ct_full` (6): the same with full symmetric positive definite Kp, Kd (log-Cholesky);
- `adaptive` (32): Slotine-Li adaptive control, diagonal Lambda, K_D and a full positive
  definite 7x7 Gamma (log-Cholesky, 28), the initial estimate 50 % off, on the periodic task
  below (on the move, whose torque limits bind, every good controller reaches the same floor);
- `feedforward` (42): a Fourier feedforward (constant + 10 harmonics per joint) added to
  computed torque on a model 20 % off, learning the correction of a repeated periodic task
  (one period of the README's reference, ISE + 1e-6 effort), from rollouts of the task.

Methods, at the same budget of closed-loop rollouts on the training arms (48 evaluations of
the B = 16 arms, 768 rollouts): the gradient (optax Adam; L-BFGS with optax's zoom line
search, every evaluation of its line search counted; `lbfgs_val`, L-BFGS on 12 of the 16 arms
keeping the iterate with the lowest loss on the other 4, early stopping on a validation split,
its validation runs counted; `lbfgs_bounded`, L-BFGS with the gains bounded by `sj.tune`'s
`bounds` to what the RK4 step resolves, `step_bounds`, on the computed-torque problems),
random search (uniform in a box of the
same unconstrained parameters: `Problem`'s box), and CMA-ES (`cma`, started at the same point
as the gradient, in coordinates scaled by the box's half-widths). A gradient step counts as
the B rollouts it simulates (forward and backward); wall times are reported beside. The
gradient runs through the full horizon (1 s, or one period of pi s): these closed loops are
stable, and `gain_tuning.py`'s diagnostic finds the gradient norm flat with the horizon, so
no truncation is needed. Every method's parameters are kept along the run; the held-out
loss is measured at a quarter, a half and all of the budget.

Equal wall time as well: random search and CMA-ES go on past the rollout budget for as long
as Adam's run took (compilation excluded; at most `WALL_EVALS_FACTOR` budgets), and every
method is judged again on the held-out arms at a quarter, a half and all of Adam's wall time.

Reported (figures and JSON): held-out loss against rollouts and against wall time per
problem (mean over seeds), the winner at the full budget and at equal wall time, and the
compile times.
quick=True: two problems (ct_diag, feedforward), 4 training and 8 held-out arms, short runs,
one seed.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402, F401 - first: float64 before scarajax is imported
import cma  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from _common import cli, option, out_dir, periodic_reference, write_json  # noqa: E402

import scarajax as sj  # noqa: E402
from scarajax.tuning import from_theta, population_loss, to_theta  # noqa: E402

MOVE_LOSS = sj.TrackingError() + 1e-6 * sj.Effort() + 10.0 * sj.Overshoot()
TASK_LOSS = sj.TrackingError() + 1e-6 * sj.Effort()
TAU_MAX = (80.0, 40.0)
POP = 8  # candidates per batched evaluation (random search, CMA-ES, held-out)
METHODS = ("adam", "lbfgs", "lbfgs_val", "lbfgs_bounded", "random_search", "cma_es")
GRADIENT = ("adam", "lbfgs", "lbfgs_val", "lbfgs_bounded")
BOUNDED = ("lbfgs_bounded",)  # run on the problems with step bounds (`step_bounds`) only
STEP_BOUND = 0.5
"""The bound on `|s| dt` for every pole `s` of the nominal closed loop (see `step_bounds`)."""
N_VALIDATION = 4  # of the B training arms, held apart by lbfgs_val to pick its iterate
WALL_FRACTIONS = (0.25, 0.5, 1.0)  # of Adam's wall time, where every method is judged again
WALL_EVALS_FACTOR = 10  # the baselines' cap at equal wall time, in rollout budgets
UNCERTAINTY = sj.Uncertainty.all(0.2, payload_max=0.5)


class Problem:
    """A tuning problem: the controller, the tuned fields (and which are signed), the run,
    the loss, Adam's step and the search box per field.

    The box `(low, high)` bounds a gain's entries (a vector's, a matrix's diagonal) or a signed
    field's; in the unconstrained parameters it is `[log low, log high]` for a vector gain,
    half of it on the diagonal of a log-Cholesky factor (which holds `log sqrt(K_ii)`) and
    `+-sqrt(high) / 2` on its off-diagonal entries."""

    def __init__(self, name, controller, fields, free, run, loss, q0, lr, box, bounds=None):
        self.name, self.controller, self.fields, self.free = name, controller, fields, free
        self.run, self.loss, self.q0, self.lr = run, loss, q0, lr
        self.step_bounds = bounds  # `sj.tune`'s bounds for the bounded methods (None: not run)
        theta0 = {n: self.to_theta(n, getattr(controller, n)) for n in fields}
        self.shapes = {n: np.shape(v) for n, v in theta0.items()}
        self.x0 = self.flat(theta0)
        bounds = {n: self.bounds(n, box[n]) for n in fields}
        self.lo = self.flat({n: b[0] for n, b in bounds.items()})
        self.hi = self.flat({n: b[1] for n, b in bounds.items()})
        if not np.all((self.lo <= self.x0) & (self.x0 <= self.hi)):
            raise ValueError(f"{name}: the starting point lies outside the search box")

    def is_matrix(self, n) -> bool:
        """A matrix gain (log-Cholesky); a signed field of any shape is a plain array."""
        return n not in self.free and len(self.shapes[n]) == 2

    def bounds(self, n, box):
        lo, hi = box
        s = self.shapes[n]
        if n in self.free:
            return np.full(s, lo), np.full(s, hi)
        if len(s) < 2:
            return np.full(s, np.log(lo)), np.full(s, np.log(hi))
        off = 0.5 * np.sqrt(hi)
        low, high = np.full(s, -off), np.full(s, off)
        np.fill_diagonal(low, 0.5 * np.log(lo))
        np.fill_diagonal(high, 0.5 * np.log(hi))
        return low, high

    @property
    def dim(self) -> int:
        """The number of parameters (a symmetric matrix counts its lower triangle)."""
        return int(self.x0.size)

    def to_theta(self, n, v):
        v = np.asarray(v, float)
        return v if n in self.free else np.asarray(to_theta(v, n))

    def flat(self, theta: dict) -> np.ndarray:
        """The parameters as one vector: a matrix's lower triangle only (the log-Cholesky
        parameterization ignores the upper one)."""
        parts = []
        for n, s in self.shapes.items():
            th = np.asarray(theta[n])
            parts.append(th[np.tril_indices(s[0])] if self.is_matrix(n) else np.ravel(th))
        return np.concatenate(parts)

    def values(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """The fields' values of a flat parameter vector `x`."""
        out, i = {}, 0
        for n, s in self.shapes.items():
            if self.is_matrix(n):
                k = s[0] * (s[0] + 1) // 2
                th = np.zeros(s)
                th[np.tril_indices(s[0])] = x[i : i + k]
            else:
                k = int(np.prod(s))
                th = x[i : i + k].reshape(s)
            i += k
            out[n] = th if n in self.free else np.asarray(from_theta(jnp.asarray(th)))
        return out

    def population(self, xs: np.ndarray) -> dict[str, np.ndarray]:
        vals = [self.values(x) for x in xs]
        return {n: np.stack([v[n] for v in vals]) for n in self.fields}


def matrix(K):
    K = np.asarray(K, float)
    return np.diag(K) if K.ndim == 1 else K


def step_bounds(dt: float) -> dict[str, tuple[float, float]]:
    r"""Computed torque's gains that the RK4 step `dt` resolves: with the model exact the error
    obeys $\ddot e + K_d \dot e + K_p e = 0$, whose poles have $|s| \le \max(K_d, \sqrt{K_p})$
    (for a matrix gain, its eigenvalues), so `Kd dt <= STEP_BOUND` and `Kp dt^2 <= STEP_BOUND^2`
    keep every pole at `|s| dt <= STEP_BOUND = 0.5`: a fifth of RK4's stability limit on the
    negative real axis (2.79), room for the model error that scales the effective gains per arm
    (`M_hat / M`), and an RK4 step that is accurate there (local error ~(0.5)^5 / 120 = 3e-4 of the
    step's change). The lower bounds are far below any useful gain (0.01 s^-2, 0.01 s^-1)."""
    return {"Kp": (1e-2, (STEP_BOUND / dt) ** 2), "Kd": (1e-2, STEP_BOUND / dt)}


def problems(quick: bool):
    p = sj.default_arm()
    a = sj.base_parameters(p)
    dt = 5e-3 if quick else 1e-3
    move_run = sj.RunConfig(t1=0.6 if quick else 1.0, dt=dt, save_every=5 if not quick else 2, tau_max=TAU_MAX)
    ref = sj.Quintic(jnp.zeros(2), jnp.array([0.8, -0.6]), 0.5)
    Kp, Kd = sj.ComputedTorque.critically_damped(4.0)
    q0 = jnp.zeros(2)

    ct_box = {"Kp": (4.0, 2500.0), "Kd": (1.0, 150.0)}  # gain_tuning's box (omega from 2 to 50 rad/s)
    # computed torque with diagonal gains, and (full run) the same gains as full matrices
    gains = [("ct_diag", Kp, Kd)] + ([] if quick else [("ct_full", matrix(Kp), matrix(Kd))])
    out = [
        Problem(
            name,
            sj.ComputedTorque(ref, 1.1 * a, Kp=P, Kd=D),
            ("Kp", "Kd"),
            (),
            move_run,
            MOVE_LOSS,
            q0,
            0.2,
            ct_box,
            bounds=step_bounds(move_run.dt),
        )
        for name, P, D in gains
    ]
    task = periodic_reference()
    task_run = sj.RunConfig(
        t1=float(np.pi) / (4 if quick else 1), dt=5e-3 if quick else 2e-3, save_every=2, tau_max=TAU_MAX
    )
    if not quick:
        # on the repeated task (the move above saturates the torque: every good controller
        # reaches the same floor there), starting from an estimate 50 % off
        out.append(
            Problem(
                "adaptive",
                sj.Adaptive(task, 0.5 * a, Lambda=np.full(2, 5.0), K_D=np.full(2, 10.0), Gamma=0.2 * np.eye(7)),
                ("Lambda", "K_D", "Gamma"),
                (),
                task_run,
                TASK_LOSS,
                task(0.0).q,
                0.2,
                {"Lambda": (1.0, 50.0), "K_D": (1.0, 200.0), "Gamma": (1e-3, 10.0)},
            )
        )
    n_harm = 2 if quick else 10
    Kp6, Kd6 = sj.ComputedTorque.critically_damped(6.0)
    ff = sj.FourierFeedforward.zeros(sj.ComputedTorque(task, 0.8 * a, Kp=Kp6, Kd=Kd6), n_harm, task.omega)
    out.append(
        Problem(
            "feedforward",
            ff,
            ("c", "a", "b"),
            ("c", "a", "b"),
            task_run,
            TASK_LOSS,
            task(0.0).q,
            0.05,
            {k: (-1.0, 1.0) for k in ("c", "a", "b")},  # N m per coefficient
        )
    )
    return out


# --------------------------------------------------------------------------------------------
# The methods: each returns the parameters it holds along the run, with rollouts and seconds


def run_gradient(pb, plants, optimizer, budget_evals, B, best_so_far=True, bounds=None):
    """A gradient method through `sj.tune` for `budget_evals` evaluations of the B arms (with
    `bounds` on the gains if given); its parameters at each entry are the best so far on the
    training arms (`best_so_far`) or the iterate itself."""
    r = sj.tune(
        pb.controller,
        plants,
        pb.loss,
        optimizer,
        steps=budget_evals,
        q0=pb.q0,
        run=pb.run,
        gains=pb.fields,
        free=pb.free,
        bounds=bounds,
        max_rollouts=budget_evals * B,
    )
    xs = [pb.flat({n: pb.to_theta(n, g[n]) for n in pb.fields}) for g in r.gains_history]
    best = np.minimum.accumulate(np.where(np.isfinite(r.loss_history), r.loss_history, np.inf))
    # the best iterate so far at each entry (what a user would keep)
    finite = np.where(np.isfinite(r.loss_history), r.loss_history, np.inf)
    idx = [int(np.argmin(finite[: i + 1])) if best_so_far else i for i in range(len(xs))]
    return dict(
        x=[xs[i] for i in idx],
        train=best.tolist() if best_so_far else r.loss_history.tolist(),
        rollouts=r.rollouts_history.tolist(),
        seconds=r.seconds_history.tolist(),
        compile_s=r.compile_seconds,
    )


def run_validated(pb, plants, optimizer, budget_evals, B, n_val=N_VALIDATION):
    """The gradient with early stopping on a validation split of the training arms: the
    optimizer sees `B - n_val` of them, and of its iterates the one with the lowest loss on the
    other `n_val` is kept. Its rollouts, the validation's counted, stay within the budget: the
    fit gets `budget_evals` evaluations of its `B - n_val` arms, and each of its at most
    `budget_evals` iterates is validated once on `n_val` arms."""
    fit = jax.tree.map(lambda x: x[: B - n_val], plants)
    val = jax.tree.map(lambda x: x[B - n_val :], plants)
    r = run_gradient(pb, fit, optimizer, budget_evals, B - n_val, best_so_far=False)

    def validate(xs):
        n = len(xs)
        xs = list(xs) + [xs[-1]] * (POP - n)
        return population_loss(pb.controller, val, pb.loss, pb.population(np.stack(xs)), q0=pb.q0, run=pb.run)[:n]

    t0 = time.perf_counter()
    validate(r["x"][:1])  # compiles the validation's evaluation (timed apart, as compilation)
    compile_val = time.perf_counter() - t0
    losses = []
    t0 = time.perf_counter()
    for start in range(0, len(r["x"]), POP):
        losses += validate(r["x"][start : start + POP]).tolist()
    seconds_val = time.perf_counter() - t0  # validating every iterate
    losses = np.where(np.isfinite(losses), losses, np.inf)
    idx = [int(np.argmin(losses[: i + 1])) for i in range(len(losses))]
    per = seconds_val / len(losses)
    return dict(
        x=[r["x"][i] for i in idx],
        train=[float(r["train"][i]) for i in idx],  # the fit loss of the iterate kept
        validation=[float(losses[i]) for i in idx],
        rollouts=[ro + n_val * (i + 1) for i, ro in enumerate(r["rollouts"])],
        seconds=[sec + per * (i + 1) for i, sec in enumerate(r["seconds"])],
        compile_s=r["compile_s"] + compile_val,
        kept_iterate=idx[-1],
    )


def run_population(pb, plants, budget_evals, seed, kind, wall_s=0.0, max_evals=None):
    """Random search or CMA-ES for `budget_evals` evaluations of the batch, and on past them
    while its wall time is below `wall_s` (the equal-wall-time comparison), up to `max_evals`."""
    rng = np.random.default_rng(seed)
    B = plants.batch_shape[0]
    kw = dict(q0=pb.q0, run=pb.run)
    t0 = time.perf_counter()
    population_loss(pb.controller, plants, pb.loss, pb.population(np.repeat(pb.x0[None], POP, 0)), **kw)  # compile
    compile_s = time.perf_counter() - t0
    best_x, best_l = pb.x0, np.inf
    xs, train, rollouts, seconds = [], [], [], []
    t0 = time.perf_counter()
    if kind == "cma_es":
        es = cma.CMAEvolutionStrategy(
            np.zeros(pb.x0.size), 0.5, dict(popsize=POP, seed=seed + 1, verbose=-9, CMA_diagonal=False)
        )
    done = 0
    max_evals = budget_evals if max_evals is None else max_evals

    def more():
        if done + POP <= budget_evals:
            return True
        return bool(seconds) and seconds[-1] < wall_s and done + POP <= max_evals

    while more():
        if kind == "cma_es":
            z = np.asarray(es.ask())
        else:
            z = rng.uniform(-1.0, 1.0, (POP, pb.x0.size))
        # random search: uniform in the box; CMA-ES: from the starting point, in coordinates
        # scaled by the box's half-widths
        cand = pb.lo + 0.5 * (z + 1) * (pb.hi - pb.lo) if kind == "random_search" else pb.x0 + z * 0.5 * (pb.hi - pb.lo)
        ls = population_loss(pb.controller, plants, pb.loss, pb.population(cand), **kw)
        ls = np.where(np.isfinite(ls), ls, np.inf)  # a diverged candidate never wins
        if kind == "cma_es":
            es.tell(list(z), np.where(np.isfinite(ls), ls, 1e30).tolist())
        done += POP
        i = int(np.argmin(ls))
        if ls[i] < best_l:
            best_l, best_x = float(ls[i]), cand[i]
        xs.append(best_x)
        train.append(best_l)
        rollouts.append(done * B)
        seconds.append(time.perf_counter() - t0)
    return dict(x=xs, train=train, rollouts=rollouts, seconds=seconds, compile_s=compile_s)


def last(history, limit) -> int:
    """The index of the last entry of `history` at or below `limit` (-1 if none is)."""
    ok = [i for i, v in enumerate(history) if v <= limit]
    return ok[-1] if ok else -1


def held_out(pb, test_plants, xs, B, run=None):
    """Mean loss over the held-out arms of each parameter vector (chunks of the training
    batch size and of POP candidates: the compiled evaluation of the training is reused);
    `run` (default the problem's) for the resolution check."""
    n_test = test_plants.batch_shape[0]
    out = []
    for start in range(0, len(xs), POP):
        chunk = list(xs[start : start + POP])
        n = len(chunk)
        chunk += [chunk[-1]] * (POP - n)
        values = pb.population(np.stack(chunk))
        per_chunk = [
            population_loss(
                pb.controller,
                jax.tree.map(lambda x, i=i: x[i : i + B], test_plants),
                pb.loss,
                values,
                q0=pb.q0,
                run=pb.run if run is None else run,
            )
            for i in range(0, n_test, B)
        ]
        out += np.mean(per_chunk, axis=0)[:n].tolist()  # equal chunks: the mean over every held-out arm
    return [float(v) if np.isfinite(v) else float("nan") for v in out]


def main(
    quick: bool = False,
    out: str | None = None,
    only: str | None = None,
    seeds: int | None = None,
    methods: str | None = None,
) -> dict:
    """`only`: a comma-separated list of the problems to run (default all); `seeds`: how many
    seeds (default 3, 1 quick); `methods`: a comma-separated list of the methods to run (default
    all; Adam always runs: its wall time is the equal-wall-time budget)."""
    path = out_dir("tuning_study", out)
    B, n_test, budget, n_seeds = (4, 8, 8, 1) if quick else (16, 64, 48, 3)
    seeds = list(range(n_seeds if seeds is None else seeds))
    chosen = problems(quick)
    if only is not None:
        names = only.split(",")
        unknown = sorted(set(names) - {pb.name for pb in chosen})
        if unknown:
            raise ValueError(f"tuning_study: --only names {unknown}; the problems are {[pb.name for pb in chosen]}")
        chosen = [pb for pb in chosen if pb.name in names]
    wanted = METHODS
    if methods is not None:
        unknown = sorted(set(methods.split(",")) - set(METHODS))
        if unknown:
            raise ValueError(f"tuning_study: --methods names {unknown}; the methods are {list(METHODS)}")
        wanted = [m for m in METHODS if m == "adam" or m in methods.split(",")]
    checkpoints = [budget // 4, budget // 2, budget]
    p = sj.default_arm()
    test_plants_all = sj.sample_plants(p, UNCERTAINTY, jax.random.key(1000), n_test)
    results = dict(
        config=dict(
            B=B,
            held_out=n_test,
            budget_evaluations=budget,
            budget_rollouts=budget * B,
            seeds=seeds,
            popsize=POP,
            checkpoints_evaluations=checkpoints,
        ),
        problems={},
    )
    for pb in chosen:
        print(f"--- {pb.name}: {pb.dim} parameters", flush=True)
        methods = [m for m in wanted if pb.step_bounds is not None or m not in BOUNDED]
        rec = dict(dim=pb.dim, methods={m: [] for m in methods}, bounds=pb.step_bounds)
        for seed in seeds:
            plants = sj.sample_plants(p, UNCERTAINTY, jax.random.key(seed), B)
            runs = {"adam": run_gradient(pb, plants, optax.adam(pb.lr), budget, B)}
            # equal wall time: the baselines go on past the rollout budget for as long as Adam
            # took (compilation excluded), up to WALL_EVALS_FACTOR times the budget
            wall = runs["adam"]["seconds"][-1]
            if "lbfgs" in methods:
                runs["lbfgs"] = run_gradient(pb, plants, optax.lbfgs(), budget, B)
            if "lbfgs_val" in methods:
                n_val = N_VALIDATION if B > 4 else 1
                runs["lbfgs_val"] = run_validated(pb, plants, optax.lbfgs(), budget, B, n_val)
            if "lbfgs_bounded" in methods:
                runs["lbfgs_bounded"] = run_gradient(pb, plants, optax.lbfgs(), budget, B, bounds=pb.step_bounds)
            for kind in ("random_search", "cma_es"):
                if kind in methods:
                    runs[kind] = run_population(pb, plants, budget, seed, kind, wall, WALL_EVALS_FACTOR * budget)
            for m, r in runs.items():
                # held-out loss of the parameters held at each checkpoint budget of rollouts,
                # and at a quarter, a half and all of Adam's wall time (-1: the starting point)
                at = [last(r["rollouts"], c * B) for c in checkpoints]
                at_wall = [last(r["seconds"], f * wall) for f in WALL_FRACTIONS]
                xs = [r["x"][i] if i >= 0 else pb.x0 for i in at + at_wall]
                ho_all = held_out(pb, test_plants_all, xs, B)
                ho, ho_wall = ho_all[: len(at)], ho_all[len(at) :]
                end = at[-1]
                entry = dict(
                    seed=seed,
                    held_out=ho,
                    held_out_rollouts=[r["rollouts"][i] for i in at],
                    held_out_seconds=[r["seconds"][i] for i in at],
                    held_out_at_wall=ho_wall,
                    wall_budget_s=wall,
                    at_wall_seconds=[f * wall for f in WALL_FRACTIONS],
                    at_wall_rollouts=[r["rollouts"][i] if i >= 0 else 0 for i in at_wall],
                    train_best=r["train"][: end + 1],
                    train_at_wall=r["train"][at_wall[-1]] if at_wall[-1] >= 0 else None,
                    rollouts=r["rollouts"],
                    seconds=r["seconds"],
                    rollouts_used=r["rollouts"][end],
                    wall_s=r["seconds"][end],
                    compile_s=r["compile_s"],
                    diverged=not np.all(np.isfinite(ho_all)),
                    final_values={k: np.asarray(v).tolist() for k, v in pb.values(r["x"][end]).items()},
                )
                rec["methods"][m].append(entry)
                print(
                    f"{pb.name:12s} seed {seed} {m:14s} held-out {ho[-1]:10.4g} train {r['train'][end]:10.4g} "
                    f"rollouts {r['rollouts'][end]:5d} wall {r['seconds'][end]:6.1f} s compile {r['compile_s']:5.1f} s"
                    f" | at Adam's {wall:.1f} s: held-out {ho_wall[-1]:10.4g}"
                    f" after {entry['at_wall_rollouts'][-1]} rollouts",
                    flush=True,
                )
            # the resolution check: every method's final parameters judged again on the same
            # held-out arms with half the RK4 step; a loss that changes is the integrator's
            # (gains past what the step resolves), not the arm's
            fine = dataclasses.replace(pb.run, dt=pb.run.dt / 2, save_every=2 * pb.run.save_every)
            finals = [rec["methods"][m][-1] for m in methods]
            xs_final = [runs[m]["x"][last(runs[m]["rollouts"], budget * B)] for m in methods]
            for m, e, v in zip(methods, finals, held_out(pb, test_plants_all, xs_final, B, run=fine), strict=True):
                e["held_out_half_dt"] = v
                print(
                    f"{pb.name:12s} seed {seed} {m:14s} held-out with dt/2 {v:10.4g}"
                    f" (with dt {e['held_out'][-1]:10.4g})",
                    flush=True,
                )
        rec["initial_held_out"] = held_out(pb, test_plants_all, [pb.x0], B)[0]
        summary = {}
        for m, entries in rec["methods"].items():
            ho = np.array([e["held_out"] for e in entries])
            summary[m] = dict(
                held_out_mean=np.mean(ho, axis=0).tolist(),
                held_out_final_mean=float(np.mean(ho[:, -1])),
                held_out_final_per_seed=ho[:, -1].tolist(),
                held_out_at_wall_mean=np.mean([e["held_out_at_wall"] for e in entries], axis=0).tolist(),
                held_out_half_dt_mean=float(np.mean([e["held_out_half_dt"] for e in entries])),
                held_out_at_wall_per_seed=[e["held_out_at_wall"][-1] for e in entries],
                rollouts_at_wall_mean=float(np.mean([e["at_wall_rollouts"][-1] for e in entries])),
                wall_s_mean=float(np.mean([e["wall_s"] for e in entries])),
                compile_s_first=float(entries[0]["compile_s"]),
                rollouts_used_max=int(max(e["rollouts_used"] for e in entries)),
                any_diverged=any(e["diverged"] for e in entries),
            )
        rec["summary"] = summary
        grads = [m for m in GRADIENT if m in summary]
        bases = [m for m in ("random_search", "cma_es") if m in summary]
        rec["winner"] = min(summary, key=lambda m: summary[m]["held_out_final_mean"])
        at_wall = {m: summary[m]["held_out_at_wall_mean"][-1] for m in methods}
        rec["winner_at_wall"] = min(at_wall, key=at_wall.get)
        if bases:  # (none with --methods naming gradient methods only: no verdict)
            grad_best = min(summary[m]["held_out_final_mean"] for m in grads)
            base_best = min(summary[m]["held_out_final_mean"] for m in bases)
            rec["gradient_over_best_baseline"] = grad_best / base_best
            rec["gradient_wins"] = bool(grad_best < base_best)
            # per seed too: the best gradient method against the best baseline of the same seed
            rec["gradient_wins_per_seed"] = [
                min(summary[m]["held_out_final_per_seed"][i] for m in grads)
                < min(summary[m]["held_out_final_per_seed"][i] for m in bases)
                for i in range(len(seeds))
            ]
            # at equal wall time (Adam's): every method's held-out loss where Adam's run ended
            rec["gradient_wins_at_wall"] = bool(min(at_wall[m] for m in grads) < min(at_wall[m] for m in bases))
        else:
            rec.update(gradient_over_best_baseline=None, gradient_wins=None, gradient_wins_per_seed=None)
            rec["gradient_wins_at_wall"] = None
        results["problems"][pb.name] = rec

    figures = plot(results, path, checkpoints, B)
    results["figures"] = figures
    results["gradient_wins_from_dim"] = min(
        (r["dim"] for r in results["problems"].values() if r["gradient_wins"]), default=None
    )
    write_json(path / "tuning_study.json", results)
    print(f"\nheld-out loss (mean over {len(seeds)} seeds, {n_test} held-out arms) at {budget * B} rollouts")
    head = " ".join(f"{m:>14s}" for m in ("initial", *METHODS))
    print(f"{'problem':12s} {'dim':>4s} {head}  winner   grad/best-baseline")
    for name, r in results["problems"].items():
        s = r["summary"]
        cells = " ".join(f"{s[m]['held_out_final_mean']:14.4g}" if m in s else f"{'-':>14s}" for m in METHODS)
        print(
            f"{name:12s} {r['dim']:4d} {r['initial_held_out']:14.4g} {cells}  {r['winner']:8s} "
            + ("-" if r["gradient_over_best_baseline"] is None else f"{r['gradient_over_best_baseline']:.3f}")
        )
    print("\nheld-out loss (mean over seeds) at equal wall time: Adam's, compilation excluded")
    print(f"{'problem':12s} {'wall s':>7s} " + " ".join(f"{m:>22s}" for m in METHODS) + "  winner")
    for name, r in results["problems"].items():
        s = r["summary"]
        wall = np.mean([e["wall_budget_s"] for e in r["methods"]["adam"]])
        cells = " ".join(
            f"{s[m]['held_out_at_wall_mean'][-1]:11.4g} ({s[m]['rollouts_at_wall_mean']:6.0f} r)"
            if m in s
            else f"{'-':>22s}"
            for m in METHODS
        )
        print(f"{name:12s} {wall:7.1f} {cells}  {r['winner_at_wall']}")
    print("\nthe resolution check: held-out loss (mean over seeds) of the final gains with dt, and with dt/2")
    print(f"{'problem':12s} " + " ".join(f"{m:>22s}" for m in METHODS))
    for name, r in results["problems"].items():
        s = r["summary"]
        cells = " ".join(
            f"{s[m]['held_out_final_mean']:10.4g} / {s[m]['held_out_half_dt_mean']:9.4g}" if m in s else f"{'-':>22s}"
            for m in METHODS
        )
        print(f"{name:12s} {cells}")
    summaries = [r["summary"] for r in results["problems"].values()]
    print(
        f"{'wall s':32s} "
        + " ".join(
            f"{np.mean([s[m]['wall_s_mean'] for s in summaries if m in s]):14.1f}"
            if any(m in s for s in summaries)
            else f"{'-':>14s}"
            for m in METHODS
        )
        + "  (mean over problems, compilation excluded)"
    )
    print(f"results in {path}")
    return results


def plot(results, path, checkpoints, B):
    probs = results["problems"]
    fig, axes = plt.subplots(2, len(probs), figsize=(4.2 * len(probs), 7), squeeze=False)
    for j, (name, r) in enumerate(probs.items()):
        for m in r["methods"]:
            entries = r["methods"][m]
            ho = np.mean([e["held_out"] for e in entries], axis=0)
            ro = np.mean([e["held_out_rollouts"] for e in entries], axis=0)
            # against wall time: judged at fractions of Adam's wall time (the baselines go on
            # past the rollout budget until then)
            sec = np.mean([e["at_wall_seconds"] for e in entries], axis=0)
            ho_wall = np.mean([e["held_out_at_wall"] for e in entries], axis=0)
            axes[0, j].semilogy(ro, ho, "o-", label=m)
            axes[1, j].semilogy(sec, ho_wall, "o-", label=m)
        axes[0, j].set_title(f"{name} ({r['dim']} parameters)")
        axes[0, j].set_xlabel(f"closed-loop rollouts ({B} training arms each)")
        axes[1, j].set_xlabel("wall time s (compilation excluded), up to Adam's")
        for i in range(2):
            axes[i, j].set_ylabel("held-out loss (mean)")
            axes[i, j].grid(alpha=0.3)
        axes[0, j].legend(fontsize=7)
    fig.tight_layout()
    f = path / "tuning_study.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    return [str(f)]


if __name__ == "__main__":
    cli(
        main,
        option("--only", default=None, help="comma-separated problems to run (default: all)"),
        option("--methods", default=None, help="comma-separated methods to run (default: all; adam always runs)"),
        option("--seeds", type=int, default=None, help="number of seeds (default 3; 1 with --quick)"),
    )
