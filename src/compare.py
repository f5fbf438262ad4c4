"""`python src/compare.py <evaluation A> <evaluation B> [--labels A B]`: two evaluations of the same images, image
by image (recalls with intervals, the images only one localizes, McNemar p). All logic lives in
sldstar.evaluation.compare."""

from sldstar.evaluation.compare import main

if __name__ == "__main__":
    main()
