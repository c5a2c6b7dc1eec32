"""The runtime stands on its own: loading a scene and pressing into it imports none of the
validation machinery (scikit-fem, tetgen, the FEM references of ``mjbem.reference``)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCRIPT = """
import json, sys
import numpy as np
import pytest
import mjbem
from mjbem.models import MODELS_DIR

model, data, plugin = mjbem.load_scene(MODELS_DIR / "scenes" / "liver.xml")
probe = model.body("probe").mocapid[0]
for _ in range(100):
    data.mocap_pos[probe, 2] -= 5.5e-4        # 5.5 cm in 100 steps: into the liver
    plugin.step()
force = float(np.linalg.norm(data.sensor("liver_force").data))
banned = sorted(m for m in sys.modules
                if m.split(".")[0] in ("skfem", "tetgen") or m.startswith("mjbem.reference"))
print(json.dumps({"force": force, "banned": banned}))
"""


@pytest.mark.slow      # several seconds: the full run only
def test_stepping_a_scene_imports_no_reference_module():
    run = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["force"] > 0.0, "the probe must have pressed the liver"
    assert result["banned"] == [], result["banned"]
