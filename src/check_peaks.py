"""`python src/check_peaks.py <member best.ckpt> [--split train] [--images 40]`: do the heatmap peaks land on the
landmarks? Prints, for the landmarks labelled visible, the fraction whose heatmap arg-max lies within 2 cells of the
true projection (issue #4's training-fit check). All logic lives in sldstar.evaluation.peak_check."""

import argparse
import json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("checkpoint",
                        help="a member checkpoint, e.g. data/models/<scene>/<ensemble>/member_0/best.ckpt")
    parser.add_argument("--split", default="train", choices=["train", "val", "test"])
    parser.add_argument("--images", type=int, default=40, help="evenly spaced images of the split (0: all)")
    parser.add_argument("--max-cells", type=float, default=2.0)
    parser.add_argument("--threshold", type=float, default=0.3, help="detection threshold on the peak value")
    args = parser.parse_args()

    # imported once the arguments are read: --help and a bad argument answer without loading torch (seconds)
    from sldstar.evaluation.peak_check import check_checkpoint

    offsets, about = check_checkpoint(args.checkpoint, split=args.split, max_images=args.images or None)
    print(json.dumps({**about, **offsets.summary(args.max_cells, args.threshold)}, indent=1))


if __name__ == "__main__":
    main()
