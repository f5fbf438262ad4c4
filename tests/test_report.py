"""report.py on a sweep over the shared tiny ensemble (laid out as Hydra writes one, and a real ``train.py -m``
sweep: slow) and on a sweep with a failed job (slow)."""

import base64
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import TINY_TRAINING
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
# the shared tiny ensemble's settings: a 20x2 (or 20x1) job reuses (or copies) its members instead of training
TINY = ["scene=synthetic_tiny", "logger=csv", "prepare.pictures=false", *TINY_TRAINING]
EXPONENTS = ("0", "2")


def _sweep(tmp_path, data_dir, name, params):
    sweep_dir = tmp_path / name
    cmd = [sys.executable, str(ROOT / "src" / "train.py"), "-m", f"paths.data_dir={data_dir}", *TINY, *params,
           f"hydra.sweep.dir={sweep_dir}"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=900,
                          env={**__import__("os").environ, "WANDB_MODE": "offline"})
    return sweep_dir, proc


@pytest.fixture(scope="module")
def solver_sweep(tiny_ensemble, tmp_path_factory):
    """``solver.weight_exponent=0,2`` over the shared ensemble, laid out as Hydra's multirun writes it
    (``multirun.yaml``; ``<n>_<overrides>/.hydra/{overrides,config}.yaml``; each job's ``metrics.json``), each job
    evaluated here in this process. test_report_on_a_real_sweep makes the same sweep with ``train.py -m``."""
    from sldstar.pipelines.localize import evaluate_ensemble

    sweep = tmp_path_factory.mktemp("solver_sweep")
    (sweep / "multirun.yaml").write_text(yaml.safe_dump(
        {"hydra": {"overrides": {"task": [f"solver.weight_exponent={','.join(EXPONENTS)}"]}}}))
    for n, exponent in enumerate(EXPONENTS):
        job = sweep / f"{n}_solver.weight_exponent={exponent}"
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"solver.weight_exponent={exponent}"]))
        cfg = tiny_ensemble.cfg.copy()
        cfg.solver.weight_exponent = float(exponent)
        (job / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
        evaluate_ensemble(tiny_ensemble.ensemble_dir, {"solver": {"weight_exponent": float(exponent)}}, out_dir=job,
                          progress=False)
    return sweep


@pytest.fixture(scope="module")
def weight_sweep(tiny_ensemble, data_dir, tmp_path_factory):
    """The same solver sweep made by ``train.py -m`` (the shared ensemble's members are reused, not trained)."""
    sweep_dir, proc = _sweep(tmp_path_factory.mktemp("sweeps"), data_dir, "weights",
                             ["ensemble=20x2", f"solver.weight_exponent={','.join(EXPONENTS)}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return sweep_dir


def _check_report(sweep, tiny_ensemble, out):
    """The report of a two-job weight-exponent sweep over the shared ensemble: tables, plots and report.html."""
    from sldstar.pipelines.report import report

    result = report([sweep], out)
    assert [j.status for j in result["jobs"]] == ["ok", "ok"]
    md = (out / "jobs.md").read_text()
    assert "solver.weight_exponent=0" in md and "solver.weight_exponent=2" in md
    csv_lines = (out / "jobs.csv").read_text().splitlines()
    assert csv_lines[0].startswith("job,status,recall_5cm_5deg") and len(csv_lines) == 3
    # the worst member's training-image coverage, read from each job's ensemble.json
    assert "train_image_coverage_min" in csv_lines[0]
    assert all(0.0 < j.metrics["train_image_coverage_min"] <= 1.0 for j in result["jobs"])
    assert {j.metrics["ensemble_dir"] for j in result["jobs"]} == {str(tiny_ensemble.ensemble_dir)}
    assert (out / "accuracy_vs_speed.png").stat().st_size > 1000
    assert (out / "label_quality.png").exists()
    # report.html: the same tables and every plot on one page, the plots embedded (test_dashboards opens it)
    page = (out / "report.html").read_text()
    assert "solver.weight_exponent=0" in page and "solver.weight_exponent=2" in page and "5cm/5° (%)" in page
    embedded = [base64.b64decode(e) for e in re.findall(r'src="data:image/png;base64,([^"]+)"', page)]
    assert embedded == [p.read_bytes() for p in result["plots"]] and len(embedded) >= 2
    # the second job re-solved from cached detections
    metrics = [json.loads((j.folder / "metrics.json").read_text()) for j in result["jobs"]]
    assert metrics[1]["predictions_cached"] is True
    assert [m["solver"]["weight_exponent"] for m in metrics] == [float(e) for e in EXPONENTS]


def test_report_tables_and_plots(solver_sweep, tiny_ensemble, tmp_path):
    _check_report(solver_sweep, tiny_ensemble, tmp_path / "report")


@pytest.mark.slow  # a train.py -m subprocess
def test_report_on_a_real_sweep(weight_sweep, tiny_ensemble, tmp_path):
    _check_report(weight_sweep, tiny_ensemble, tmp_path / "report")


@pytest.mark.slow  # two more subprocesses (a sweep and report.py's command line)
def test_report_lists_failed_job(tiny_ensemble, data_dir, tmp_path):
    from sldstar.pipelines.report import main

    # 400 landmarks in one network do not exist in the 80-landmark tiny scene: that job fails.
    sweep_dir, proc = _sweep(tmp_path, data_dir, "failing", ["ensemble=20x1,400x1"])
    assert proc.returncode != 0 and "needs 400 landmarks" in proc.stderr
    out = subprocess.run([sys.executable, str(ROOT / "src" / "report.py"), str(sweep_dir)], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "1 of 2 jobs have no metrics" in out.stdout and "ensemble=400x1: failed" in out.stdout
    del main


def test_jobs_table_marks_memory_that_predates_the_evaluation(tmp_path):
    from sldstar.pipelines.report import Job, jobs_table

    base = {"recall_5cm_5deg": 0.5, "peak_memory_mb": 1200.0}
    jobs = [Job(tmp_path, ("partition=default",), tmp_path, {**base, "peak_memory_from_earlier_work": False}),
            Job(tmp_path, ("partition=fps",), tmp_path, {**base, "peak_memory_mb": 2060.0,
                                                          "peak_memory_from_earlier_work": True})]
    md, csv_text = jobs_table(jobs)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in md.splitlines() if line.startswith("| partition")}
    assert "2.06e+03*" in rows["partition=fps"] and "1.2e+03 |" in rows["partition=default"]
    assert "not this job's inference figure" in md
    assert csv_text.splitlines()[0].endswith("peak_memory_from_earlier_work,members_stopped_by_max_time")
    assert csv_text.splitlines()[2].endswith("True,")
    md_clean, _ = jobs_table(jobs[:1])
    assert "*" not in md_clean and "†" not in md_clean


def test_jobs_table_marks_ensembles_the_time_guard_cut_short(tmp_path):
    import json

    from sldstar.pipelines.report import Job, _with_training_record, jobs_table

    ens = tmp_path / "ens"
    for k, stopped in enumerate([False, True]):
        (ens / f"member_{k}").mkdir(parents=True)
        (ens / f"member_{k}" / "done.json").write_text(json.dumps({"stopped_by_max_time": stopped, "epochs": 29}))
    (ens / "ensemble.json").write_text(json.dumps({"members": [{"member": 0}, {"member": 1}]}))
    metrics = _with_training_record({"recall_5cm_5deg": 0.45, "ensemble_dir": str(ens)})
    assert metrics["members_stopped_by_max_time"] == [1]
    md, csv_text = jobs_table([Job(tmp_path, ("visibility=sfm",), tmp_path, metrics)])
    assert "45.0†" in md and "trainer.max_time stopped" in md
    assert csv_text.splitlines()[1].endswith(",1")
