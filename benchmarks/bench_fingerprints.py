"""Cost of the input fingerprints and checks of a no-op ``prepare`` (docs/reliability.md).

Run from the repository root, on a prepared default scene (``python src/prepare.py`` once before):

    python benchmarks/bench_fingerprints.py
    git archive main src conf | tar -x -C /tmp/main && \\
        python benchmarks/bench_fingerprints.py --compare /tmp/main/src --runs 5   # and another source tree

Table 1 (subprocesses, wall seconds, median of ``--runs``): ``python <src>/prepare.py`` with every stage fresh,
for this checkout and for the ``--compare`` tree (its own stage records must be fresh too), run alternately so that
both see the same machine load. Table 2 (in this process): ``validate_config``, and ``prepare_from_config`` with
the digest records warm (the no-op) and cold (``<scene>/.digests.json`` removed: every input is hashed once, what
a first run or a copied scene pays), with the number and size of the files hashed.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


def run_prepare(src: Path, overrides: list[str]) -> float:
    """Wall seconds of ``python <src>/prepare.py`` (which imports the sldstar package beside it)."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        subprocess.run([sys.executable, str(src / "prepare.py"), *overrides, f"hydra.run.dir={run_dir}"],
                       cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - start


def timed(fn) -> float:
    """Wall seconds of ``fn()``, its printing (the label quality table) swallowed."""
    with contextlib.redirect_stdout(io.StringIO()):
        start = time.perf_counter()
        fn()
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compare", type=Path, help="another source tree (its src/ folder) to time alongside")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("overrides", nargs="*", help="prepare overrides (default: the default scene)")
    args = parser.parse_args()

    trees = {"this checkout": ROOT / "src"} | ({"--compare": args.compare.resolve()} if args.compare else {})
    seconds: dict[str, list[float]] = {name: [] for name in trees}
    for _ in range(args.runs):
        for name, src in trees.items():
            seconds[name].append(run_prepare(src, args.overrides))
    print(f"`python benchmarks/bench_fingerprints.py {' '.join(sys.argv[1:])}`\n")
    print("| source tree | no-op `python src/prepare.py`, median s | runs (s) |")
    print("|---|---|---|")
    for name, values in seconds.items():
        print(f"| {name} ({trees[name]}) | {statistics.median(values):.2f} | "
              f"{', '.join(f'{v:.2f}' for v in values)} |")

    from sldstar.pipelines.prepare import prepare_from_config
    from sldstar.pipelines.validate import validate_config

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="prepare", overrides=args.overrides)
    timed(lambda: prepare_from_config(cfg))  # imports and caches outside the timings
    t_validate = timed(lambda: validate_config(cfg))
    t_warm = statistics.median(timed(lambda: prepare_from_config(cfg)) for _ in range(args.runs))
    store = Path(cfg.scene.root) / cfg.scene.name / ".digests.json"
    shutil.move(store, store.with_suffix(".bench"))
    try:
        t_cold = timed(lambda: prepare_from_config(cfg))
        records = json.loads(store.read_text())
    finally:
        shutil.move(store.with_suffix(".bench"), store)
    hashed_mb = sum(r["size"] for r in records.values()) / 2**20
    print("\n| in process | seconds |")
    print("|---|---|")
    print(f"| validate_config of the prepare config | {t_validate:.3f} |")
    print(f"| prepare_from_config, all stages fresh, digest records warm (the no-op) | {t_warm:.3f} |")
    print(f"| the same with the digest records removed ({len(records)} files, {hashed_mb:.0f} MB hashed once) | "
          f"{t_cold:.3f} |")


if __name__ == "__main__":
    main()
