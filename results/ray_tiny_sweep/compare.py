import json, pathlib
a, b = pathlib.Path("/tmp/demo/serial/cells"), pathlib.Path("/tmp/demo/ray/cells")
strip = {"train_s", "wall_s", "command"}
same = 0
for f in sorted(a.glob("*.json")):
    x = {k: v for k, v in json.loads(f.read_text()).items() if k not in strip}
    y = {k: v for k, v in json.loads((b / f.name).read_text()).items() if k not in strip}
    print(f.name, "same" if x == y else f"DIFFERENT {x} {y}", x["success_rate"], x["mean_length"])
    same += x == y
print(same, "of", len(list(a.glob('*.json'))), "cells identical (all fields but train_s, wall_s, command)")
