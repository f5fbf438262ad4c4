"""``python -m sldstar.scene.synthetic --root data --name synthetic [--seed S] [--set key=value ...] [--force]``

Generates (or reuses, when its config hash is unchanged) a synthetic scene and prints the timings of every
stage and the scene statistics: SfM points, mean track length, distance of the points to the exact mesh,
and the number of GT-visible SfM points and landmarks per test image.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import fields

from sldstar.scene.synthetic.config import SyntheticConfigError, SyntheticSceneConfig
from sldstar.scene.synthetic.generate import generate_scene, is_generated, load_generation_report


def parse_overrides(pairs: list[str]) -> dict:
    """``key=value`` strings -> dict; values are JSON (``[3.0, 4.0]``, ``2``, ``true``) or plain strings."""
    known = {f.name for f in fields(SyntheticSceneConfig)}
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in known:
            raise SyntheticConfigError(f"--set {pair!r}: expected key=value with key one of {sorted(known)}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _fmt_summary(d: dict | None) -> str:
    if not d or d.get("median") is None:
        return "n/a"
    return f"median {d['median']:.1f}, mean {d['mean']:.1f}, min {d['min']:.0f}, max {d['max']:.0f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sldstar.scene.synthetic", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default="data", help="data root (the scene goes to <root>/<name>)")
    parser.add_argument("--name", default="synthetic", help="scene name")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: the config's)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a SyntheticSceneConfig field (repeatable), e.g. --set num_rooms=2")
    parser.add_argument("--force", action="store_true", help="regenerate even if the cached scene matches")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    values = parse_overrides(args.overrides)
    if args.seed is not None:
        values["seed"] = args.seed
    cfg = SyntheticSceneConfig(**values)
    cached = not args.force and is_generated(cfg, args.root, args.name)
    start = time.perf_counter()
    scene = generate_scene(cfg, args.root, args.name, force=args.force, progress=not args.quiet)
    elapsed = time.perf_counter() - start
    report = load_generation_report(args.root, args.name)

    print(f"scene: {scene.scene_dir} ({scene.num_images} images; "
          + ", ".join(f"{s} {len(scene.split_indices(s))}" for s in ("train", "val", "test")) + ")")
    print("cache hit: nothing regenerated" if cached else f"generated in {elapsed:.1f} s")
    print("timings of the generation [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in report["seconds"].items()))
    st = report["statistics"]
    print(f"SfM ({report['sfm']}): {st['num_points']} points, mean track length {st['mean_track_length']:.1f}, "
          f"mean reprojection error {st['mean_reprojection_error_px']:.2f} px")
    d = st["point_to_mesh_m"]
    print(f"SfM point to exact mesh: median {100 * d['median']:.2f} cm, {100 * d['fraction_within_2cm']:.1f}% "
          "within 2 cm")
    print(f"GT-visible SfM points per test image: {_fmt_summary(st['visible_sfm_points_per_test_image'])}")
    lm = st["landmarks"]
    if "error" in lm:
        print(f"landmarks ({lm['num_landmarks']}): selection impossible: {lm['error']}")
    else:
        share = 100 * lm["fraction_of_test_images_with_40_or_more"]
        print(f"GT-visible landmarks ({lm['num_landmarks']}) per test image: "
              f"{_fmt_summary(lm['visible_per_test_image'])}; {share:.0f}% of test images see >= 40")
    return 0


if __name__ == "__main__":
    sys.exit(main())
