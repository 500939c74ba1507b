"""Shared helpers for the experiment scripts: output folder, float64, JSON."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # experiments choose float64; the library does not

import matplotlib  # noqa: E402

matplotlib.use("Agg")

DEFAULT_OUT = Path(__file__).resolve().parent / "out"


def out_dir(name: str, out: str | os.PathLike | None = None) -> Path:
    path = Path(out) if out is not None else DEFAULT_OUT / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, default=float))
