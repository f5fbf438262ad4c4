"""Collect the jobs of one or more Hydra sweeps into the paper's tables and plots (``python src/report.py``).

For every sweep folder (``multirun/<task>/<time>/``) it reads ``multirun.yaml`` (what the sweep asked for), expands
the swept overrides into the expected job list, and matches each expected job to its folder's ``metrics.json``.
Jobs without metrics are listed as missing or failed, never dropped. A single run's folder (``outputs/<task>/<time>``,
with ``.hydra/`` and ``metrics.json``) is one job.

Outputs (in ``--out``, default ``<first sweep>/report``):
- ``jobs.md`` / ``jobs.csv``: one row per job: swept values, recall at 5 cm/5 deg and 10 cm/10 deg, median errors,
  time per image (network / detection / solver), model size, peak memory, median angular error (all detections
  and the first 100 landmarks), detections per image, the worst member's training-image coverage, and which
  members trainer.max_time stopped early (marked †);
- ``recall_by_scene.md`` / ``.csv``: recall at 5 cm/5 deg per scene and the average (the paper's table shape), when
  the sweeps cover several scenes (or one: then it is one column plus the average);
- ``methods.md`` / ``.csv`` (paper Table 4): one row per job with its method (SLD* for the trained ensembles, the
  ``method`` of other localizers' metrics.json, e.g. ``sift_baseline`` from ``src/baseline.py``) and scene: recall
  at 5 cm/5 deg, median errors, time per image and map size (``map_size_mb``, or the ensemble's fp32 weights);
- ``accuracy_vs_speed.png`` (paper Fig. 5), ``recall_vs_landmarks.png`` (capacity sweeps),
  ``label_quality.png`` (precision / recall per visibility source, from the scenes' label-quality reports);
- ``report.html``: all of the above on one self-contained page (the tables, the plots embedded as base64 PNG, the
  jobs without metrics), to open in any browser or send as one file.
"""

from __future__ import annotations

import argparse
import base64
import csv
import html
import io
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from sldstar.io_utils import atomic_path, atomic_write_text

COLUMNS = [
    ("recall_5cm_5deg", "5cm/5° (%)", 100.0), ("recall_10cm_10deg", "10cm/10° (%)", 100.0),
    ("median_trans_err_cm", "med. trans (cm)", 1.0), ("median_rot_err_deg", "med. rot (°)", 1.0),
    ("time_per_image_s", "time/img (s)", 1.0), ("time_network_s", "network (s)", 1.0),
    ("time_detection_s", "detection (s)", 1.0), ("time_solver_s", "solver (s)", 1.0),
    ("model_size_mb", "size (MB)", 1.0), ("peak_memory_mb", "memory (MB)", 1.0),
    ("median_angular_err_deg", "ang. err (°)", 1.0),
    ("median_angular_err_deg_first100", "ang. err first 100 (°)", 1.0),
    ("detections_per_image", "det./img", 1.0),
    # from the ensemble's ensemble.json, not metrics.json: the worst member's share of training images that see
    # any of its landmarks (a spatial partition leaves some networks without positives in many images)
    ("train_image_coverage_min", "train coverage, min (%)", 100.0),
]


@dataclass
class Job:
    sweep: Path
    overrides: tuple[str, ...]
    folder: Path | None = None
    metrics: dict | None = None
    config: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return ",".join(self.overrides) or "(base)"

    @property
    def status(self) -> str:
        if self.metrics is not None:
            return "ok"
        return "missing" if self.folder is None else "failed (no metrics.json)"


def _sweep_values(value) -> list[str]:
    """Expand a sweeper value ('a,b,c', 'range(0,4)', a list) with Hydra's own override parser."""
    text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
    override = OverridesParser.create().parse_override(f"key={text}")
    if override.is_sweep_override():
        return [str(v) for v in override.sweep_string_iterator()]
    return [override.get_value_element_as_str()]


def expected_jobs(sweep: Path) -> list[tuple[str, ...]]:
    """The cartesian product of the sweep's parameters, as override strings, in Hydra's job order."""
    cfg = yaml.safe_load((sweep / "multirun.yaml").read_text())
    params = dict(cfg.get("hydra", {}).get("sweeper", {}).get("params") or {})
    for ov in cfg.get("hydra", {}).get("overrides", {}).get("task", []) or []:
        key, _, val = ov.partition("=")
        if "," in val or val.startswith(("range(", "choice(", "glob(")):
            params[key.lstrip("+~")] = val
    keys = list(params)
    grids = [[f"{k}={v}" for v in _sweep_values(params[k])] for k in keys]
    return [tuple(c) for c in itertools.product(*grids)] if grids else [()]


def _resolved(cfg_file: Path) -> dict:
    """A job's saved config with interpolations (e.g. ${paths.data_dir}) resolved where possible."""
    cfg = OmegaConf.load(cfg_file)
    try:
        return OmegaConf.to_container(cfg, resolve=True)
    except Exception:  # noqa: BLE001 - an unresolvable key (e.g. ${hydra:...}) leaves the raw values
        return OmegaConf.to_container(cfg, resolve=False)


def _load_job(job: Job) -> Job:
    """Fill in a job's metrics and resolved config from its folder."""
    folder = job.folder
    if (folder / "metrics.json").is_file():
        job.metrics = _with_training_record(json.loads((folder / "metrics.json").read_text()))
    cfg_file = folder / ".hydra" / "config.yaml"
    if cfg_file.is_file():
        job.config = _resolved(cfg_file)
    return job


def collect(sweeps: list[Path]) -> list[Job]:
    jobs: list[Job] = []
    for sweep in sweeps:
        sweep = Path(sweep)
        if not (sweep / "multirun.yaml").is_file() and (sweep / ".hydra" / "overrides.yaml").is_file():
            overrides = yaml.safe_load((sweep / ".hydra" / "overrides.yaml").read_text()) or []
            jobs.append(_load_job(Job(sweep, tuple(overrides), sweep)))  # a single run
            continue
        if not (sweep / "multirun.yaml").is_file():
            raise FileNotFoundError(f"{sweep}: neither a Hydra sweep folder (multirun.yaml) nor a run folder "
                                    "(.hydra/overrides.yaml)")
        found = {}
        for folder in sorted(p for p in sweep.iterdir() if (p / ".hydra" / "overrides.yaml").is_file()):
            ovs = yaml.safe_load((folder / ".hydra" / "overrides.yaml").read_text()) or []
            found[frozenset(ovs)] = folder
        for expected in expected_jobs(sweep):
            folder = next((f for ovs, f in found.items() if set(expected) <= ovs), None)
            job = Job(sweep, expected, folder)
            jobs.append(_load_job(job) if folder is not None else job)
    return jobs


def _with_training_record(metrics: dict) -> dict:
    """Add what the evaluated ensemble's folder records about its training: ``train_image_coverage_min`` from
    ``ensemble.json`` (when it records coverage) and ``members_stopped_by_max_time`` from the members' done.json."""
    ensemble = Path(metrics["ensemble_dir"]) if metrics.get("ensemble_dir") else None
    if ensemble is None or not (ensemble / "ensemble.json").is_file():
        return metrics
    members = json.loads((ensemble / "ensemble.json").read_text())["members"]
    cov = [m["train_image_coverage"] for m in members if "train_image_coverage" in m]
    done = {m["member"]: ensemble / f"member_{m['member']}" / "done.json" for m in members}
    stopped = [k for k, d in done.items() if d.is_file() and json.loads(d.read_text()).get("stopped_by_max_time")]
    return {**metrics, **({"train_image_coverage_min": min(cov)} if cov else {}),
            "members_stopped_by_max_time": stopped}


def _fmt(v, scale) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v * scale:.1f}" if scale == 100.0 else f"{v:.3g}"


def jobs_rows(jobs: list[Job]) -> tuple[list[str], list[list[str]], list[str]]:
    """The jobs table as (header, rows of formatted cells, footnotes), for the markdown and the HTML page."""
    head = ["job", "status", *[c[1] for c in COLUMNS]]
    rows = [[j.label, j.status, *[_cell(j, k, s) for k, _, s in COLUMNS]] for j in jobs]
    notes = []
    if any(_stopped_by_guard(j) for j in jobs):
        notes.append("† trainer.max_time stopped at least one of this ensemble's networks before its last epoch "
                     "(`members_stopped_by_max_time` in jobs.csv); rerun with a larger trainer.max_time to finish "
                     "them.")
    if any(_memory_from_earlier_work(j) for j in jobs):
        notes.append("* the process's peak memory was reached before this evaluation (by training, or by an earlier "
                     "job of the same sweep process), so it is not this job's inference figure; "
                     "`python src/localize.py run_dir=<ensemble folder>` measures that alone.")
    return head, rows, notes


def _markdown_table(head: list[str], rows: list[list[str]]) -> str:
    md = "| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n"
    return md + "".join("| " + " | ".join(r) + " |\n" for r in rows)


def jobs_table(jobs: list[Job]) -> tuple[str, str]:
    """Markdown and CSV of every job (failed and missing ones included, with their status)."""
    head, rows, notes = jobs_rows(jobs)
    md = _markdown_table(head, rows)
    for note in notes:  # a leading * would start a markdown list
        md += "\n" + ("\\" + note if note.startswith("*") else note) + "\n"
    buf = io.StringIO()
    w = csv.writer(buf)
    extra = ["peak_memory_from_earlier_work", "members_stopped_by_max_time"]
    w.writerow(["job", "status", *[c[0] for c in COLUMNS], *extra])
    for j in jobs:
        m = j.metrics or {}
        w.writerow([j.label, j.status, *[m.get(k, "") for k, _, _ in COLUMNS],
                    m.get(extra[0], ""), " ".join(map(str, m.get(extra[1], [])))])
    return md, buf.getvalue()


def _cell(job: Job, key: str, scale: float) -> str:
    """A formatted metric, marked as the table's footnotes say: a peak memory set before the evaluation (*), a
    recall of an ensemble whose training the time guard cut short (†)."""
    mark = "*" if key == "peak_memory_mb" and _memory_from_earlier_work(job) else ""
    mark += "†" if key == "recall_5cm_5deg" and _stopped_by_guard(job) else ""
    return _fmt((job.metrics or {}).get(key), scale) + mark


#: The trained ensembles' metrics.json has no ``method``: their method is named by their ``model.architecture``
#: (the keys of sldstar.models.detectors.DETECTORS; tests/test_baseline.py keeps the two equal).
ENSEMBLE_METHOD = "SLD*"
ARCHITECTURE_METHODS = {"sldstar": ENSEMBLE_METHOD, "sldstar_shared": ENSEMBLE_METHOD, "sld_public": "SLD (public)",
                        "sld": "SLD (ResNet-18)"}
METHOD_COLUMNS = [("recall_5cm_5deg", "5cm/5° (%)", 100.0), ("median_trans_err_cm", "med. trans (cm)", 1.0),
                  ("median_rot_err_deg", "med. rot (°)", 1.0), ("time_per_image_s", "time/img (s)", 1.0),
                  # CPU seconds per query where the localizer measures them (the baseline): wall time on a shared
                  # machine says more about the other jobs than about the method
                  ("cpu_time_per_image_s", "CPU/img (s)", 1.0), ("size_mb", "map size (MB)", 1.0)]


def method_of(job: Job) -> str:
    """The localizer's own ``method`` (the SIFT baseline), else the trained ensemble's architecture's method."""
    if "method" in (job.metrics or {}):
        return job.metrics["method"]
    architecture = (job.config.get("model") or {}).get("architecture", "sldstar")
    return ARCHITECTURE_METHODS.get(architecture, architecture)


def scene_of(job: Job) -> str:
    return (job.config.get("scene") or {}).get("name") or (job.metrics or {}).get("scene", "?")


def methods_table(jobs: list[Job]) -> tuple[str, str]:
    """Paper Table 4: one row per job, method and scene first, then recall, median errors, time per image and
    the map's size: ``map_size_mb`` where the localizer reports one (the SIFT baseline's features, 3D points and
    retrieval index), else ``model_size_mb`` (an ensemble's map is its networks' fp32 weights)."""
    head = ["method", "scene", "job", *[c[1] for c in METHOD_COLUMNS]]
    rows = []
    for j in sorted(jobs, key=lambda j: (scene_of(j), method_of(j) != ENSEMBLE_METHOD, method_of(j))):
        m = dict(j.metrics or {})
        m["size_mb"] = m.get("map_size_mb", m.get("model_size_mb"))
        rows.append([method_of(j), scene_of(j), j.label, *[(_fmt(m.get(k), s), m.get(k, "")) for k, _, s in
                                                              METHOD_COLUMNS]])
    md = "| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n"
    md += "".join("| " + " | ".join([*r[:3], *[c[0] for c in r[3:]]]) + " |\n" for r in rows)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "scene", "job", *[c[0] for c in METHOD_COLUMNS]])
    for r in rows:
        w.writerow([*r[:3], *[c[1] for c in r[3:]]])
    return md, buf.getvalue()


def _stopped_by_guard(job: Job) -> bool:
    return bool((job.metrics or {}).get("members_stopped_by_max_time"))


def _memory_from_earlier_work(job: Job) -> bool:
    """True when a CPU job's peak RSS predates its evaluation (training or an earlier job of the process set it)."""
    return bool((job.metrics or {}).get("peak_memory_from_earlier_work"))


def _scene_table(jobs: list[Job]) -> tuple[list[str], list[tuple[str, list[float]]]]:
    """Header and (setting, [recall per scene..., average]) rows of the recall-by-scene table, recalls as fractions
    (NaN where a job has no metrics; the average only where every scene has one)."""
    table: dict[str, dict[str, float]] = {}
    scenes: list[str] = []
    for j in jobs:
        scene = (j.config.get("scene") or {}).get("name", "?")
        if scene not in scenes:
            scenes.append(scene)
        row = ",".join(o for o in j.overrides if not o.startswith("scene")) or "(base)"
        table.setdefault(row, {})[scene] = (j.metrics or {}).get("recall_5cm_5deg", np.nan)
    rows = []
    for row, vals in table.items():
        v = [vals.get(s, np.nan) for s in scenes]
        avg = float(np.mean(v)) if np.all(np.isfinite(v)) else np.nan
        rows.append((row, [*v, avg]))
    return ["setting", *scenes, "avg."], rows


def scene_rows(jobs: list[Job]) -> tuple[list[str], list[list[str]]]:
    """The recall-by-scene table with formatted cells (%), for the markdown and the HTML page."""
    head, rows = _scene_table(jobs)
    return head, [[row, *[_fmt(x, 100.0) for x in values]] for row, values in rows]


def recall_by_scene(jobs: list[Job]) -> tuple[str, str]:
    """Recall at 5 cm/5 deg (%) per scene and the average over scenes, rows = the swept values minus the scene."""
    head, rows = _scene_table(jobs)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(head)
    for row, values in rows:
        w.writerow([row, *[f"{100 * x:.2f}" if np.isfinite(x) else "" for x in values]])
    return _markdown_table(*scene_rows(jobs)), buf.getvalue()


def _plt():
    # here, not at the top: the non-interactive backend must be chosen before pyplot is imported, and a module
    # that imports this one (a notebook) must not have its backend switched
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_accuracy_vs_speed(jobs: list[Job], out: Path) -> Path | None:
    """Paper Fig. 5: recall at 5 cm/5 deg against time per image; marker area ~ model size."""
    ok = [j for j in jobs if j.metrics]
    if not ok:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=120)
    for j in ok:
        m = j.metrics
        ax.scatter(m["time_per_image_s"], 100 * m["recall_5cm_5deg"], s=20 + 4 * m.get("model_size_mb", 0),
                   alpha=0.7)
        ax.annotate(j.label, (m["time_per_image_s"], 100 * m["recall_5cm_5deg"]), fontsize=7,
                    xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("time per image (s)")
    ax.set_ylabel("recall at 5 cm / 5° (%)")
    ax.set_ylim(-2, 102)  # the paper's full range, so a sweep reads the same at any recall
    ax.set_title("accuracy vs speed (marker area ~ model size)")
    ax.grid(alpha=0.3)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)
    return out


def plot_recall_vs_landmarks(jobs: list[Job], out: Path) -> Path | None:
    """Capacity (paper Table 1): recall and median angular error against landmarks per network."""
    pts = sorted((j.metrics["num_landmarks"], j.metrics["recall_5cm_5deg"], j.metrics.get("median_angular_err_deg"),
                  j.metrics.get("median_angular_err_deg_first100"))
                 for j in jobs if j.metrics and j.metrics.get("num_members") == 1)
    if len(pts) < 2:
        return None
    plt = _plt()
    n, r, a, a100 = (np.array(v, dtype=float) for v in zip(*pts, strict=True))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(n, 100 * r, "o-", label="recall 5 cm / 5°")
    ax.set_xlabel("landmarks in one network")
    ax.set_ylabel("recall (%)")
    ax2 = ax.twinx()
    ax2.plot(n, a, "s--", c="tab:red", label="median angular error")
    ax2.plot(n, a100, "^:", c="tab:orange", label="same, first 100 landmarks")
    ax2.set_ylabel("median angular error of the detections (°)")
    # above the axes: at the bottom the legend covered the x label
    fig.legend(loc="upper center", bbox_to_anchor=(0.5, 1.06), fontsize=7, ncol=3)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)
    return out


def plot_label_quality(jobs: list[Job], out: Path) -> Path | None:
    """Precision and recall of each visibility source vs the synthetic ground truth (prepare's reports)."""
    reports = set()
    for j in jobs:
        scene = j.config.get("scene") or {}
        if scene.get("root") and scene.get("name"):
            reports.update(p for p in (Path(scene["root"]) / scene["name"] / "reports").glob("label_quality-*.json")
                           if not p.name.endswith(".meta.json"))
    if not reports:
        return None
    data = json.loads(sorted(reports, key=lambda p: p.stat().st_mtime)[-1].read_text())
    plt = _plt()
    sources = [s for s in data if "precision" in data[s]]
    x = np.arange(len(sources))
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=120)
    ax.bar(x - 0.2, [data[s]["precision"] for s in sources], 0.4, label="precision")
    ax.bar(x + 0.2, [data[s]["recall"] for s in sources], 0.4, label="recall")
    ax.set_xticks(x, sources)
    ax.set_ylim(0, 1.05)
    ax.set_title("visibility labels vs ground truth (train images)")
    ax.legend()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    plt.close(fig)
    return out


def html_page(sweeps: list[Path], jobs: list[Job], plots: list[Path]) -> str:
    """``report.html``: the jobs table (with its footnotes), the recall-by-scene table, every plot embedded as a
    base64 PNG and the jobs without metrics; no file or network reference, so the page is the whole report."""
    title = "sldstar report: " + ", ".join(Path(s).name for s in sweeps)

    def table(head, rows):
        cells = "".join(f"<th>{html.escape(h)}</th>" for h in head)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>\n" for r in rows)
        return f"<table>\n<thead><tr>{cells}</tr></thead>\n<tbody>\n{body}</tbody>\n</table>\n"

    head, rows, notes = jobs_rows(jobs)
    parts = [f"<h1>{html.escape(title)}</h1>",
             "<p>Sweeps: " + ", ".join(f"<code>{html.escape(str(s))}</code>" for s in sweeps) + "</p>",
             "<h2>Jobs</h2>", table(head, rows), *(f"<p class=note>{html.escape(n)}</p>" for n in notes),
             "<h2>Recall at 5 cm / 5&deg; by scene (%)</h2>", table(*scene_rows(jobs))]
    bad = [j for j in jobs if j.status != "ok"]
    if bad:
        parts.append(f"<h2>Jobs without metrics ({len(bad)} of {len(jobs)})</h2><ul>")
        parts += [f"<li>{html.escape(j.label)}: {html.escape(j.status)} "
                  f"(<code>{html.escape(str(j.folder or j.sweep))}</code>)</li>" for j in bad]
        parts.append("</ul>")
    for plot in plots:
        data = base64.b64encode(plot.read_bytes()).decode("ascii")
        parts += [f"<h2>{html.escape(plot.stem.replace('_', ' '))}</h2>",
                  f'<img alt="{html.escape(plot.stem)}" src="data:image/png;base64,{data}">']
    style = ("body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;font-size:90%}"
             "th,td{border:1px solid #bbb;padding:3px 6px;text-align:right}td:first-child,th:first-child"
             "{text-align:left}th{background:#eee}img{max-width:100%}.note{font-size:90%;color:#444}")
    return ("<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
            f"<title>{html.escape(title)}</title><style>{style}</style></head>\n<body>\n"
            + "\n".join(parts) + "\n</body></html>\n")


def report(sweeps: list[Path], out_dir: Path | None = None, use_wandb: bool = False) -> dict:
    jobs = collect(sweeps)
    out_dir = Path(out_dir or Path(sweeps[0]) / "report")
    out_dir.mkdir(parents=True, exist_ok=True)
    md, csv_text = jobs_table(jobs)
    scene_md, scene_csv = recall_by_scene(jobs)
    methods_md, methods_csv = methods_table(jobs)
    atomic_write_text(out_dir / "methods.md", methods_md)
    atomic_write_text(out_dir / "methods.csv", methods_csv)
    atomic_write_text(out_dir / "jobs.md", md)
    atomic_write_text(out_dir / "jobs.csv", csv_text)
    atomic_write_text(out_dir / "recall_by_scene.md", scene_md)
    atomic_write_text(out_dir / "recall_by_scene.csv", scene_csv)
    plots = [p for p in (plot_accuracy_vs_speed(jobs, out_dir / "accuracy_vs_speed.png"),
                         plot_recall_vs_landmarks(jobs, out_dir / "recall_vs_landmarks.png"),
                         plot_label_quality(jobs, out_dir / "label_quality.png")) if p is not None]
    atomic_write_text(out_dir / "report.html", html_page(sweeps, jobs, plots))
    bad = [j for j in jobs if j.status != "ok"]
    print(md)
    print(scene_md)
    print(methods_md)
    if bad:
        print(f"{len(bad)} of {len(jobs)} jobs have no metrics:")
        for j in bad:
            print(f"  - {j.label}: {j.status} ({j.folder or j.sweep})")
    if use_wandb:
        import wandb  # only for --wandb: a heavy import the tables and plots do not need

        run = wandb.init(project="sldstar", job_type="report", name=f"report-{Path(sweeps[0]).name}")
        run.log({"jobs": _wandb_table(csv_text), "recall_by_scene": _wandb_table(scene_csv),
                 **{p.stem: wandb.Image(str(p)) for p in plots}})
        run.finish()
    return {"jobs": jobs, "out_dir": out_dir, "plots": plots, "failed": bad}


def _wandb_table(csv_text: str):
    import wandb  # only for --wandb (see report)

    rows = list(csv.reader(io.StringIO(csv_text)))
    return wandb.Table(columns=rows[0], data=rows[1:])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweeps", nargs="+", type=Path,
                   help="Hydra multirun folders (multirun/<task>/<time>) or single run folders (outputs/<task>/<time>)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: <first sweep>/report)")
    p.add_argument("--wandb", action="store_true", help="also log the tables and plots to wandb")
    a = p.parse_args(argv)
    result = report(a.sweeps, a.out, a.wandb)
    print(f"tables and plots in {result['out_dir']}")
