"""Reproduce the paper's depth tables (I-VIII) at full size: same as `jaxservo depth-tables`.

python experiments/depth_tables.py [--config configs/depth_tables.yaml] [--out DIR]
"""

import sys

from jaxservo.cli import main

if __name__ == "__main__":
    sys.exit(main(["depth-tables", *sys.argv[1:]]))
