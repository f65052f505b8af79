"""Interim main job: until the paper reproduction exists, simulate the default robot and plot it.

python examples/reproduce_paper.py --out out/
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from simulate_robot import main  # noqa: E402

if __name__ == "__main__":
    main()
