"""Compare the serial and the Ray sweep cell by cell (every field but the wall-clock ones).

python results/ray_tiny_sweep/compare.py [SERIAL_DIR RAY_DIR]   (default: the folders here)
"""

import json
import pathlib
import sys

here = pathlib.Path(__file__).resolve().parent
a, b = (
    (pathlib.Path(p) for p in sys.argv[1:3])
    if len(sys.argv) > 2
    else (here / "serial", here / "ray")
)
a, b = a / "cells" if (a / "cells").is_dir() else a, b / "cells" if (b / "cells").is_dir() else b
strip = {"train_s", "wall_s", "command"}
same = 0
for f in sorted(a.glob("*.json")):
    x = {k: v for k, v in json.loads(f.read_text()).items() if k not in strip}
    y = {k: v for k, v in json.loads((b / f.name).read_text()).items() if k not in strip}
    print(f.name, "same" if x == y else f"DIFFERENT {x} {y}", x["success_rate"], x["mean_length"])
    same += x == y
n = len(list(a.glob("*.json")))
print(same, "of", n, "cells identical (all fields but train_s, wall_s, command)")
