"""jaxservo's depth solvers vs OpenCV on 10,000 random square poses, exact and rounded pixels.
Same as `jaxservo compare-opencv --config configs/compare_opencv.yaml`.

  python experiments/compare_opencv.py [--config configs/compare_opencv.yaml] [--out DIR]
"""

import sys

from jaxservo.cli import main

if __name__ == "__main__":
    args = sys.argv[1:]
    if "--config" not in args:
        args = ["--config", "configs/compare_opencv.yaml", *args]
    sys.exit(main(["compare-opencv", *args]))
