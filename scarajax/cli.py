"""The `scarajax` command line.

The command line chooses the precision (float64 by default, `--float32` to opt out); the
library itself never flips JAX's global switches.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _enable_precision(args: argparse.Namespace) -> None:
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from .mjcf import to_mjcf
    from .params import (
        BASE_PARAMETER_NAMES,
        PHYSICAL_FIELDS,
        base_parameters,
        default_arm,
        is_physically_consistent,
    )

    p = default_arm()
    if args.horizontal:
        p = p.replace(g=0.0)
    a = np.asarray(base_parameters(p))
    M12, m11, m22 = a[:3]
    margin = float(m22 * (m11 - m22) - M12**2)
    consistent = bool(is_physically_consistent(a))
    phys = {k: float(v) for k, v in p.as_dict().items()}
    base = dict(zip(BASE_PARAMETER_NAMES, map(float, a), strict=True))
    if args.json:
        print(json.dumps(dict(physical=phys, base=base, consistent=consistent, det_margin=margin), indent=2))
    else:
        units = dict(
            l1="m",
            l2="m",
            d1="m",
            d2="m",
            m1="kg",
            m2="kg",
            I1="kg m^2",
            I2="kg m^2",
            D1="N m s/rad",
            D2="N m s/rad",
            g="m/s^2",
        )
        kind = "horizontal SCARA (g = 0)" if args.horizontal else "vertical plane, gravity along -y"
        print(f"scarajax default arm: two revolute joints, {kind}\n")
        print("physical parameters")
        for k in PHYSICAL_FIELDS:
            print(f"  {k:<3} = {phys[k]:<12.6g} {units[k]}")
        print("\nbase parameters a = [M12, m11, m22, D1, D2, g1, g2]")
        for k in BASE_PARAMETER_NAMES:
            print(f"  {k:<4}= {base[k]:.9g}")
        print("\nconsistency: M(q) positive definite for all q  <=>  m22 > 0 and m22 (m11 - m22) > M12^2")
        print(f"  m22 (m11 - m22) - M12^2 = {margin:.6g}  ->  {'consistent' if consistent else 'NOT consistent'}")
    if args.mjcf:
        with open(args.mjcf, "w") as f:
            f.write(to_mjcf(p))
        print(f"\nMJCF model written to {args.mjcf}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from .dataset import Dataset
    from .identification import identify
    from .params import BASE_PARAMETER_NAMES

    path = Path(args.data)
    if not path.exists():
        raise ValueError(f"--data {args.data}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        ds = Dataset.from_csv(path)
    elif suffix == ".npz":
        ds = Dataset.from_npz(path)
    else:
        raise ValueError(f"--data {args.data}: expected a .csv or .npz file")
    for name in ("window", "segment", "steps"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name} must be a positive integer; got {v}")
    if args.window % 2 == 0:
        raise ValueError(f"--window must be odd; got {args.window}")
    kw = dict(window=args.window, order=args.order, physical=args.physical)
    if args.method == "output_error":
        kw["segment"] = args.segment
    if args.steps is not None:
        kw["steps"] = args.steps
    print(f"identifying from {path} ({ds.n} samples, dt = {float(ds.dt):.6g} s) by {args.method} ...", file=sys.stderr)
    r = identify(ds, args.method, **kw)
    a, std = np.asarray(r.a), np.asarray(r.std)
    print(f"base parameters ({args.method}), estimate +- standard error")
    for k, v, s in zip(BASE_PARAMETER_NAMES, a, std, strict=True):
        print(f"  {k:<4} = {v: .9g}  +- {s:.3g}")
    print(f"condition number of the (column-scaled) regressor: {float(r.condition_number):.4g}")
    print(f"residual RMS per joint: {', '.join(f'{x:.3g}' for x in np.asarray(r.residual_rms))}")
    print(f"physically consistent: {'yes' if bool(r.consistent) else 'NO'}")
    if args.out:
        out = r.as_dict()
        out.update(data=str(path), samples=ds.n)
        Path(args.out).write_text(json.dumps(out, indent=2))
        print(f"written to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scarajax",
        description="Differentiable JAX toolkit for the 2-DOF planar (SCARA-type) arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    info = sub.add_parser("info", help="print the built-in default arm and its base parameters")
    info.add_argument("--horizontal", action="store_true", help="the g = 0 (horizontal SCARA) variant")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.add_argument("--mjcf", metavar="FILE", help="also write the arm as a MuJoCo MJCF model")
    info.set_defaults(func=_cmd_info)

    ident = sub.add_parser(
        "identify",
        help="estimate the base parameters from a measured log (CSV or NPZ)",
        description="Estimate a = [M12, m11, m22, D1, D2, g1, g2] from a log with columns "
        "t,q1,q2,tau1,tau2 (optional qd1,qd2,qdd1,qdd2), as CSV or NPZ.",
    )
    ident.add_argument("--data", required=True, metavar="FILE", help="the log (.csv or .npz)")
    ident.add_argument("--method", choices=["least_squares", "gradient", "output_error"], default="least_squares")
    ident.add_argument("--out", metavar="FILE.json", help="write the estimate and its uncertainty as JSON")
    ident.add_argument("--window", type=int, default=51, help="Savitzky-Golay window (odd, samples)")
    ident.add_argument("--order", type=int, default=3, help="Savitzky-Golay polynomial order")
    ident.add_argument("--segment", type=int, default=500, help="output error: samples per shooting segment")
    ident.add_argument("--steps", type=int, default=None, help="optimizer iterations (gradient methods)")
    ident.add_argument("--physical", action="store_true", help="keep the estimate physically consistent")
    ident.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    ident.set_defaults(func=_cmd_identify)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _enable_precision(args)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as err:
        print(f"scarajax {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
