"""Time to map: a whole map (every member trained anew, then exported) from a prepared scene, per recipe.

    python benchmarks/bench_mapping.py                                   # 20 x 3 on the synthetic scene, 4 rows
    python benchmarks/bench_mapping.py --ensemble 150x2 --threads 2
    python benchmarks/bench_mapping.py --override trainer.max_epochs=1 --recipes independent,shared   # smoke test

Rows (one fresh models folder per run, so nothing is reused or copied from an earlier ensemble):

- ``independent``: ``experiment=cpu_ensemble`` (the CPU settings of the quickstart, one SLD* network per part, 8
  epochs each).
- ``shared``: the same recipe with ``model=sldstar_shared`` (one backbone, one head per part, trained together).
- ``independent+<runtime>`` / ``shared+<runtime>``: the map above, exported for ``--runtime`` at ``--precision``
  (``python -m sldstar.localization.runtime``; int8 includes its calibration), evaluated with that runtime.

Each map is trained with ``evaluate=false`` (the mapping time), then evaluated by ``python src/localize.py`` on the
test split (recall, network time per image). Minutes per 100 landmarks = mapping minutes / (a * b / 100); the
mapping minutes of an exported row add its export to its map's training. Every step is its own process, timed from
the outside, as a user runs it; the scene is prepared first and that time is not counted. Prints a markdown table
with the machine and this command.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

from hydra.core.override_parser.overrides_parser import OverridesParser

REPO = Path(__file__).resolve().parents[1]
# the quickstart itself trains one shared head; cpu_ensemble keeps the two recipes' epochs and settings equal
RECIPES = {"independent": ["experiment=cpu_ensemble"], "shared": ["experiment=cpu_ensemble", "model=sldstar_shared"]}
PREPARE_GROUPS = ("scene", "visibility", "paths", "prepare")  # the overrides src/prepare.py takes too


def run_timed(cmd: list[str], env: dict, log_path: Path) -> float:
    """Run ``cmd`` in the repository, output to ``log_path``; wall seconds. A failing step stops the benchmark."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    print(f"$ {shlex.join(cmd)}   (log: {log_path})", file=sys.stderr, flush=True)
    start = time.perf_counter()
    with open(log_path, "w") as log:
        code = subprocess.call(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    seconds = time.perf_counter() - start
    if code:
        raise SystemExit(f"step failed with exit code {code}: {shlex.join(cmd)}\n(see {log_path})")
    return seconds


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ensemble", default="20x3", help="ensemble config (a x b), e.g. 20x3 or 150x2")
    p.add_argument("--recipes", default="independent,shared", help="comma list of: " + ", ".join(RECIPES))
    p.add_argument("--runtime", default="openvino", help="exported runtime of the +runtime rows ('none': no rows)")
    p.add_argument("--precision", default="int8", help="inference precision of the exported rows")
    p.add_argument("--threads", type=int, default=None, help="OMP/MKL threads of every step (default: inherited)")
    p.add_argument("--override", action="append", default=[], help="extra Hydra override for every step")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "mapping",
                   help="folder of this run's models, runs and logs (a fresh sub-folder per run)")
    a = p.parse_args(argv)
    recipes = [r for r in a.recipes.split(",") if r]
    unknown = [r for r in recipes if r not in RECIPES]
    if unknown:
        p.error(f"unknown recipe(s) {unknown}; expected some of {sorted(RECIPES)}")
    work = a.out / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    # every step runs this checkout's code, as `python src/train.py` does (src/ first on the module path)
    env = dict(os.environ, WANDB_MODE="offline",
               PYTHONPATH=os.pathsep.join([str(REPO / "src"), *filter(None, [os.environ.get("PYTHONPATH")])]))
    if a.threads:
        env.update(OMP_NUM_THREADS=str(a.threads), MKL_NUM_THREADS=str(a.threads))
    py = sys.executable
    common = [f"ensemble={a.ensemble}", "logger=csv", *a.override]
    # the scene is prepared before the clock starts (a no-op when it is prepared already)
    # Hydra's parser names an override's key without its + / ++ / ~ prefix (`+scene.generator.seed=1` is scene's)
    parse = OverridesParser.create().parse_override
    prepare_overrides = [o for o in a.override if parse(o).key_or_group.split(".")[0] in PREPARE_GROUPS]
    run_timed([py, "src/prepare.py", *prepare_overrides, f"hydra.run.dir={work / 'runs' / 'prepare'}"], env,
              work / "logs" / "prepare.log")

    rows = []
    for recipe in recipes:
        runs = work / "runs" / recipe
        train_s = run_timed([py, "src/train.py", *common, *RECIPES[recipe], "evaluate=false",
                             f"paths.models_dir={work / 'models'}", f"hydra.run.dir={runs / 'train'}"],
                            env, work / "logs" / f"{recipe}-train.log")
        ensemble_dir = Path((runs / "train" / "ensemble_dir.txt").read_text().strip())
        variants = [(recipe, "torch", "float32", 0.0)]
        if a.runtime != "none":
            export_s = run_timed([py, "-m", "sldstar.localization.runtime", str(ensemble_dir), "--runtime", a.runtime,
                                  "--precision", a.precision], env, work / "logs" / f"{recipe}-export.log")
            variants.append((f"{recipe}+{a.runtime} {a.precision}", a.runtime, a.precision, export_s))
        for name, runtime, precision, export_s in variants:
            tag = name.replace("+", "_").replace(" ", "_")
            eval_dir = runs / f"localize-{tag}"
            run_timed([py, "src/localize.py", f"run_dir={ensemble_dir}", f"runtime={runtime}",
                       f"inference_precision={precision}", f"hydra.run.dir={eval_dir}", "logger=csv",
                       *[o for o in a.override if o.startswith(("solver.", "paths."))]],
                      env, work / "logs" / f"{tag}-localize.log")
            m = json.loads((eval_dir / "metrics.json").read_text())
            rows.append({"recipe": name, "networks": m["num_members"], "landmarks": m["num_landmarks"],
                         "train_s": train_s, "export_s": export_s, "recall": m["recall_5cm_5deg"],
                         "recall10": m["recall_10cm_10deg"], "images": m["num_images"],
                         "network_s": m["time_network_s"],
                         # what the map needs on disk: the exported files, or the float32 weights
                         "size_mb": m["export_size_mb"] or m["model_size_mb"]})

    cmd = "python benchmarks/bench_mapping.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    import torch  # only for the machine line (the steps above run in their own processes)

    threads = a.threads or os.environ.get("OMP_NUM_THREADS") or torch.get_num_threads()
    print(f"# Time to map, ensemble {a.ensemble}, from a prepared scene ({datetime.now():%Y-%m-%d %H:%M})")
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{threads} threads, cuda {torch.cuda.is_available()}; command: `{cmd.strip()}`; work folder {work}\n")
    print("| recipe | networks | landmarks | training (min) | export (min) | mapping (min) | min per 100 landmarks "
          "| recall 5 cm / 5 deg | recall 10 cm / 10 deg | network time per image (s) | size (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        mapping = (r["train_s"] + r["export_s"]) / 60
        print(f"| {r['recipe']} | {r['networks']} | {r['landmarks']} | {r['train_s'] / 60:.1f} | "
              f"{r['export_s'] / 60:.2f} | {mapping:.1f} | {mapping / (r['landmarks'] / 100):.2f} | "
              f"{r['recall']:.1%} ({round(r['recall'] * r['images'])}/{r['images']}) | {r['recall10']:.1%} | "
              f"{r['network_s']:.3f} | {r['size_mb']:.1f} |")


if __name__ == "__main__":
    main()
