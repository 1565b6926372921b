"""experiments/video_flicker.py's measures: a scale that drifts is seen as spread and flicker, one that holds is not."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "video_flicker.py"
# The script's metrics on frames whose prediction is the truth divided by a known scale per frame.
CHILD = """
import importlib.util, json, sys
import numpy as np
spec = importlib.util.spec_from_file_location("video_flicker", sys.argv[1])
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
rng = np.random.default_rng(0)
truth = {f"{i:06d}.png": rng.uniform(1, 20, (6, 8)) for i in range(5)}
out = {}
for name, scales in {"steady": [2.0] * 5, "drifting": [1.0, 2.0, 4.0, 2.0, 1.0]}.items():
    predicted = {frame: depth / scale for (frame, depth), scale in zip(truth.items(), scales)}
    out[name] = module.metrics(truth, predicted)
print(json.dumps(out))
"""


def test_spread_and_flicker_follow_the_per_frame_scale():
    done = subprocess.run([sys.executable, "-c", CHILD, str(SCRIPT)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    steady, drifting = result["steady"], result["drifting"]
    assert steady["frames"] == drifting["frames"] == 5
    assert steady["spread"] < 1e-9 and steady["flicker"] < 1e-9 and steady["abs_rel_one_scale"] < 1e-9
    logs = np.log([1.0, 2.0, 4.0, 2.0, 1.0])
    assert abs(drifting["spread"] - np.std(logs)) < 1e-9 and abs(drifting["flicker"] - np.log(2.0)) < 1e-9
    # One scale for the video (the median of s_i, 2) gives 2, 1, 0.5, 1, 2 times the truth.
    assert abs(drifting["abs_rel_one_scale"] - (1 + 0 + 0.5 + 0 + 1) / 5) < 1e-9
    assert drifting["abs_rel_per_frame"] < 1e-9  # median scaling per frame removes any scale
