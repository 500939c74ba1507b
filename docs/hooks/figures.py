"""Commit an experiment's figures to the documentation: copy the PNGs an experiment wrote under
`experiments/out/<name>/` (or `--src DIR`) to `docs/figures/<name>/`, re-encoded with an
adaptive palette of 256 colours (Pillow) so that each stays small (the plots are lines and flat
colours; the palette keeps them legible at a third or less of matplotlib's size).

    python docs/hooks/figures.py kinematics control_pd     # after running those experiments

Each figure also needs its caption, `docs/figures/<name>/<figure>.txt` (what to look at, and
the run that drew it); `docs/hooks/pages.py` puts both on the experiment's page, and the build
fails for a figure without one. The source files are only read.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_BYTES = 300_000  # a committed figure stays under this (tests/test_docs_figures.py)


def small_png(src: Path) -> bytes:
    """`src` re-encoded as a 256-colour palette PNG (optimized)."""
    from PIL import Image

    with Image.open(src) as im:
        rgb = im.convert("RGB")
    buf = io.BytesIO()
    rgb.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="+", help="experiment names (scripts experiments/<name>.py)")
    ap.add_argument("--src", default=None, help="the folder of the figures (default: experiments/out/<name>)")
    args = ap.parse_args(argv)
    for name in args.names:
        if not (ROOT / "experiments" / f"{name}.py").is_file():
            raise SystemExit(f"{name}: no experiments/{name}.py")
        src = Path(args.src) if args.src else ROOT / "experiments" / "out" / name
        pngs = sorted(src.glob("*.png"))
        if not pngs:
            raise SystemExit(f"{name}: no PNG figures in {src}; run python experiments/{name}.py first")
        dst = ROOT / "docs" / "figures" / name
        dst.mkdir(parents=True, exist_ok=True)
        for png in pngs:
            data = small_png(png)
            if len(data) >= MAX_BYTES:
                raise SystemExit(f"{png}: still {len(data)} bytes as a palette PNG (limit {MAX_BYTES})")
            (dst / png.name).write_bytes(data)
            caption = "" if (dst / png.with_suffix(".txt").name).exists() else "  (needs a caption .txt)"
            print(f"{dst / png.name}: {png.stat().st_size} -> {len(data)} bytes{caption}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
