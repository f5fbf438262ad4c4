"""The package works installed from a wheel, away from the checkout: no code reads the checkout's conf/ or src/."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Run inside the fresh virtual environment: import sldstar from the wheel (asserted), evaluate the tiny trained
# run and localize one image with the Python API.
SCRIPT = r"""
import json, sys
from pathlib import Path

import numpy as np
from PIL import Image

import sldstar
from sldstar.localization.localizer import Localizer
from sldstar.pipelines.localize import evaluate_ensemble
from sldstar.scene.indoor6 import Indoor6Scene

venv, run_dir, out_dir, data_dir, scene_name = (Path(a) for a in sys.argv[1:6])
assert Path(sldstar.__file__).resolve().is_relative_to(venv.resolve()), sldstar.__file__
metrics = evaluate_ensemble(run_dir, out_dir=out_dir, progress=False)
scene = Indoor6Scene(data_dir, str(scene_name))
frame = scene.frames[int(scene.split_indices("test")[0])]
result = Localizer.from_run(run_dir).localize(np.asarray(Image.open(scene.image_path(frame.name)).convert("RGB")),
                                              frame.K)
print(json.dumps({"package": sldstar.__file__, "recall": metrics["recall_5cm_5deg"],
                  "detections": int(len(result.uv))}))
"""


def _run(cmd, cwd, env):
    done = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{cmd} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


@pytest.mark.slow
def test_an_installed_wheel_localizes_a_trained_run(trained, tmp_path):
    cfg, _, run_dir = trained
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    # build from a copy of the sources: a build writes build/ and *.egg-info beside them
    source = tmp_path / "source"
    shutil.copytree(ROOT / "src" / "sldstar", source / "src" / "sldstar",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp_path / "dist",
          source], tmp_path, env)
    (wheel,) = (tmp_path / "dist").glob("sldstar-*.whl")
    # the environment's torch etc. are reused (system site packages); sldstar itself comes from the wheel, even
    # where the checkout is installed editable in that environment (--ignore-installed)
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--system-site-packages", venv], tmp_path, env)
    python = venv / "bin" / "python"
    _run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--ignore-installed", wheel], tmp_path,
         env)
    away = tmp_path / "elsewhere"  # not the checkout: nothing there to import or read by relative path
    away.mkdir()
    out = _run([python, "-c", SCRIPT, venv, run_dir, tmp_path / "out", cfg.paths.data_dir, cfg.scene.name], away,
               env)
    report = json.loads(out.strip().splitlines()[-1])
    written = json.loads((run_dir / "metrics.json").read_text())
    assert report["recall"] == written["recall_5cm_5deg"] and report["detections"] > 0
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["solver"] == written["solver"]
