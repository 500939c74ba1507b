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
