"""Two evaluations of the same images, compared image by image: is one setting's recall really higher?

On 40 query images one image is 2.5 points of recall, and two trainings of the same recipe differ by several images
(docs/cpu_training.md). A difference of recalls says little without what a paired comparison adds: which images
only one of the two localizes, and how likely a split that uneven is when neither setting is better. Per threshold:

- each recall with its 95 % Wilson interval (binomial over the images);
- ``only_a`` / ``only_b``: images within the threshold for one evaluation and not the other;
- ``p_value``: the exact two-sided McNemar test on those discordant images (a binomial test of ``only_a`` out of
  ``only_a + only_b`` at 1/2; 1.0 when no image differs). Small values mean the difference is unlikely a draw of
  which images happen to pass; it says nothing about a draw of the training itself, which only more runs show.

Reads the ``poses.txt`` that every evaluation writes (``python src/localize.py``, the training job's test
evaluation, ``python src/baseline.py``): ``python src/compare.py <evaluation A> <evaluation B>``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from sldstar.evaluation.metrics import RECALL_THRESHOLDS, within

POSES_FILE = "poses.txt"
#: The recalls compared by default: the four thresholds that bound both errors.
PAIRED_THRESHOLDS = tuple(t for t in RECALL_THRESHOLDS if t[1] is not None and t[2] is not None)
CONFIDENCE = 0.95


class CompareInputError(ValueError):
    """An evaluation's poses.txt is missing, malformed, or holds other images than the other one."""


@dataclass(frozen=True)
class PoseErrors:
    """Per-image pose errors of one evaluation, in the file's order.

    names (n,) image names; rot_err_deg (n,) degrees; trans_err_m (n,) metres (inf on failure, as poses.txt has it).
    """

    source: Path
    names: tuple[str, ...]
    rot_err_deg: np.ndarray
    trans_err_m: np.ndarray


@dataclass(frozen=True)
class PairedRecall:
    """One threshold's paired comparison (recalls as fractions; intervals (low, high) at CONFIDENCE)."""

    name: str
    num_images: int
    recall_a: float
    interval_a: tuple[float, float]
    recall_b: float
    interval_b: tuple[float, float]
    only_a: int
    only_b: int
    p_value: float


def read_pose_errors(path: str | Path) -> PoseErrors:
    """The errors of an evaluation folder's ``poses.txt`` (or of that file itself)."""
    path = Path(path)
    if path.is_dir():
        path = path / POSES_FILE
    if not path.is_file():
        raise CompareInputError(f"{path}: no such file; pass an evaluation folder (one that holds {POSES_FILE}: "
                                "the output folder of localize.py, train.py's run folder, baseline.py's) or the file")
    names, rot, trans = [], [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        fields = line.split()
        try:
            if len(fields) < 4:
                raise ValueError
            rot.append(float(fields[2]))
            trans.append(float(fields[3]))
        except ValueError:
            raise CompareInputError(f"{path}, line {number}: expected 'image_name success rot_err_deg trans_err_m "
                                    f"...' (the header of {POSES_FILE}), got {line[:80]!r}") from None
        names.append(fields[0])
    if not names:
        raise CompareInputError(f"{path}: no image lines")
    if len(set(names)) != len(names):
        raise CompareInputError(f"{path}: an image is listed twice")
    return PoseErrors(path, tuple(names), np.array(rot), np.array(trans))


def wilson_interval(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (fractions)."""
    ci = binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def mcnemar_p_value(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p-value of ``only_a`` against ``only_b`` discordant pairs (1.0 when there are none)."""
    if only_a + only_b == 0:
        return 1.0
    return float(binomtest(only_a, only_a + only_b, 0.5).pvalue)


def compare(a: PoseErrors, b: PoseErrors, thresholds=PAIRED_THRESHOLDS) -> list[PairedRecall]:
    """Paired recalls of two evaluations of the same images (matched by name; the order may differ)."""
    if set(a.names) != set(b.names):
        only = sorted(set(a.names) ^ set(b.names))
        raise CompareInputError(f"{a.source} and {b.source} hold other images ({len(a.names)} and {len(b.names)}; "
                                f"{len(only)} in one only, e.g. {only[0]}): compare evaluations of the same split")
    order = {name: i for i, name in enumerate(b.names)}
    index = np.array([order[name] for name in a.names])
    rows = []
    for name, max_trans_m, max_rot_deg in thresholds:
        pass_a = within(a.rot_err_deg, a.trans_err_m, max_trans_m, max_rot_deg)
        pass_b = within(b.rot_err_deg[index], b.trans_err_m[index], max_trans_m, max_rot_deg)
        n = len(pass_a)
        only_a, only_b = int((pass_a & ~pass_b).sum()), int((pass_b & ~pass_a).sum())
        rows.append(PairedRecall(name, n, float(pass_a.mean()), wilson_interval(int(pass_a.sum()), n),
                                 float(pass_b.mean()), wilson_interval(int(pass_b.sum()), n), only_a, only_b,
                                 mcnemar_p_value(only_a, only_b)))
    return rows


def _threshold_label(name: str) -> str:
    return name.removeprefix("recall_").replace("cm_", " cm / ").replace("deg", " deg")


def comparison_table(rows: list[PairedRecall], label_a: str = "A", label_b: str = "B") -> str:
    """Markdown: one row per threshold, recalls in percent with their intervals."""
    def pct(r: float, ci: tuple[float, float]) -> str:
        return f"{100 * r:.1f} ({100 * ci[0]:.0f}-{100 * ci[1]:.0f})"

    level = f"{100 * CONFIDENCE:.0f} %"
    head = (f"| threshold | {label_a}: recall % ({level} interval) | {label_b}: recall % ({level} interval) | "
            f"only {label_a} | only {label_b} | McNemar p |")
    lines = [head, "|" + "---|" * 6]
    for r in rows:
        lines.append(f"| {_threshold_label(r.name)} | {pct(r.recall_a, r.interval_a)} | "
                     f"{pct(r.recall_b, r.interval_b)} | {r.only_a} | {r.only_b} | {r.p_value:.3g} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", help="evaluation folder (holding poses.txt) or poses.txt of setting A")
    parser.add_argument("b", help="the same for setting B, on the same images")
    parser.add_argument("--labels", nargs=2, default=("A", "B"), metavar=("A", "B"), help="column names")
    args = parser.parse_args(argv)
    a, b = read_pose_errors(args.a), read_pose_errors(args.b)
    rows = compare(a, b)
    print(f"{args.labels[0]}: {a.source}\n{args.labels[1]}: {b.source}\n{rows[0].num_images} images\n")
    print(comparison_table(rows, *args.labels))
