"""How long `scarajax demo --quick` takes on a fresh machine, and on a second run.

    python experiments/bench_demo.py [--pairs N] [--compare CHECKOUT] [--quick] [--out DIR]

Each pair: a new, empty HOME (and cache directory), then `scarajax demo --quick --quiet` twice in
it, each in its own process: the first run compiles its programs and fills the persistent
compilation cache, the second loads them. For each run: its wall seconds, its CPU seconds
(user and system, of the process and its children), the compilation-cache entries after it
(the second run adds none when it loaded everything), and the demo's own stage table
(`results.json`'s `timing`: each stage's seconds and the part spent tracing, lowering and
compiling).

`--compare CHECKOUT` also times another checkout of the project (its `scarajax` package put
first on `PYTHONPATH`, with this environment's packages), interleaved with this one (other,
this, this, other, ... one pair each) because this machine's speed drifts by up to 2x within
an hour: only figures from one run of the script compare.

quick=True: one pair of `scarajax simulate --quick` instead (seconds, not minutes: what the
tests make).

Prints a table and writes `bench_demo.json`.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cli, option, out_dir, write_json  # noqa: E402 - float64 and the file-only backend first

_MAIN = (
    "import sys, scarajax; print('package:', scarajax.__file__, file=sys.stderr); "
    "from scarajax.cli import main; sys.exit(main(sys.argv[1:]))"
)


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _entries(cache: Path) -> int:
    return sum(1 for p in cache.iterdir() if p.name.endswith("-cache")) if cache.is_dir() else 0


def _one(args: list[str], home: Path, out: Path, checkout: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SCARAJAX_", "XLA_"))}
    env.update(HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"))
    if checkout is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(checkout).resolve()), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
    cpu0, t0 = _cpu_children(), time.perf_counter()
    # run in the new HOME: `python -c` puts its working directory first on the path, where a
    # checkout's own `scarajax` would shadow the one asked for
    r = subprocess.run(
        [sys.executable, "-c", _MAIN, *args, "--out", str(out)], env=env, capture_output=True, text=True, cwd=home
    )
    wall, cpu = time.perf_counter() - t0, _cpu_children() - cpu0
    if r.returncode != 0:
        raise RuntimeError(f"bench_demo: {' '.join(args)} failed (exit {r.returncode}):\n{r.stderr[-2000:]}")
    row = dict(wall_s=wall, cpu_s=cpu, cache_entries=_entries(home / ".cache" / "scarajax" / "jax"))
    row["package"] = next(line[len("package: ") :] for line in r.stderr.splitlines() if line.startswith("package: "))
    if checkout is not None and not Path(row["package"]).resolve().is_relative_to(Path(checkout).resolve()):
        raise RuntimeError(f"bench_demo: the run of {checkout} imported scarajax from {row['package']}")
    results = out / "results.json"
    if results.is_file():  # the demo's stage table
        timing = json.loads(results.read_text())["timing"]
        row["stages"] = {s["stage"]: dict(seconds=s["seconds"], compile_s=s["compile_s"]) for s in timing["stages"]}
        row["stages_total_s"], row["stages_compile_s"] = timing["total_s"], timing["compile_s"]
    return row


def _pair(args: list[str], checkout: str | None, work: Path) -> dict:
    home = Path(tempfile.mkdtemp(prefix="home-", dir=work))
    first = _one(args, home, home / "out-first", checkout)
    second = _one(args, home, home / "out-second", checkout)
    return dict(
        code="this checkout" if checkout is None else str(checkout),
        first=first,
        second=second,
        second_over_first=second["wall_s"] / first["wall_s"],
        second_added_entries=second["cache_entries"] - first["cache_entries"],
    )


def main(quick: bool = False, out=None, pairs: int = 2, compare: str | None = None) -> dict:
    path = out_dir("bench_demo", out)
    args = ["simulate", "--quick", "--quiet"] if quick else ["demo", "--quick", "--quiet"]
    pairs = 1 if quick else int(pairs)
    if pairs < 1:
        raise ValueError(f"bench_demo: --pairs must be at least 1; got {pairs}")
    if compare is not None and not (Path(compare) / "scarajax" / "__init__.py").is_file():
        raise ValueError(f"bench_demo: --compare {compare}: not a checkout of the project (no scarajax/__init__.py)")
    # interleaved: other, this, this, other, other, this, ...
    order = []
    for k in range(pairs):
        codes = [None] if compare is None else ([compare, None] if k % 2 == 0 else [None, compare])
        order += codes
    rows = []
    with tempfile.TemporaryDirectory(prefix="scarajax-bench-demo-") as work:
        for checkout in order:
            rows.append(_pair(args, checkout, Path(work)))
            r = rows[-1]
            print(
                f"{r['code'][:40]:40s} first {r['first']['wall_s']:6.1f} s (CPU {r['first']['cpu_s']:6.1f})  "
                f"second {r['second']['wall_s']:6.1f} s  second/first {r['second_over_first']:.2f}  "
                f"entries {r['first']['cache_entries']} (+{r['second_added_entries']})",
                flush=True,
            )
    stages = list(rows[0]["first"].get("stages", {}))
    if stages:
        print("\nstage seconds (first run / second run), compile part in brackets")
        for r in rows:
            print(f"  {r['code'][:40]}")
            for s in stages:
                a, b = r["first"]["stages"][s], r["second"]["stages"][s]
                print(
                    f"    {s[:48]:48s} {a['seconds']:6.1f} ({a['compile_s']:5.1f})  "
                    f"{b['seconds']:6.1f} ({b['compile_s']:5.1f})"
                )
    results = dict(
        command=" ".join(["scarajax", *args]),
        pairs=rows,
        load_average=list(os.getloadavg()),
        machine=dict(platform=platform.platform(), cpus=os.cpu_count(), python=platform.python_version()),
    )
    write_json(path / "bench_demo.json", results)
    return results


if __name__ == "__main__":
    cli(
        main,
        option("--pairs", type=int, default=2, help="pairs of runs (first and second) per checkout (default 2)"),
        option("--compare", default=None, help="another checkout of the project, timed interleaved with this one"),
    )
