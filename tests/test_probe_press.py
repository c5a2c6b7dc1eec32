"""A probe pressed deeper than its tip's radius: the force grows smoothly, every step.

The liver scene's probe is a 2.5 mm sphere with a capsule shaft of the same radius above it;
the main job presses it 3 mm, past the tip's equator, where the shaft starts to press too and
points at the rim of the dent drop out of contact and come back. Two things made the force
jump there (1.06 -> 1.55 N in one 2 ms step, against 0.01-0.03 N steps before and after):
the shaft's points got a contact patch of their own (a tiny one, from the shaft's small share
of the force: very stiff) instead of sharing the tip's, and a rim point that left the contact
for a step came back along a new line that asked for a different depth. Now the curved geoms
of one body share one patch (:mod:`mjbem.plugin.patch`) and a point keeps its line while it
stays near the tool (:meth:`mjbem.plugin.detection.ContactDetector.keep_in_contact`).

The main job's press descends at a constant speed; the force of a smooth press grows by a
slowly varying amount each step. Bound: no step more than four times the median step of the
press, and the force never falls (by more than 1 % of that median: the rim's points moving in
and out of the active set wobble it by 0.3 %) while the probe descends. Without the shared
patch the force fell by 0.0055 N in a step (63 % of the median); without the kept lines it
jumped by 57 medians.
"""

import numpy as np
import pytest

from mjbem.models import MODELS_DIR
from mjbem.plugin.scene import load_scene

R = 0.0025


@pytest.fixture(scope="module")
def trace():
    """The main job's press (:class:`mjbem.episode.Script`: the probe over the right lobe's
    dome, lowered to first contact, then PRESS_DEPTH deeper), up to its hold."""
    from mjbem.episode import Script

    model, data, plugin = load_scene(MODELS_DIR / "scenes" / "liver.xml")
    script = Script(model, data, plugin)
    tip = model.geom("probe_tip").id
    dt = float(model.opt.timestep)
    t, heights, forces, phases = 0.0, [], [], []
    while script.phase != "hold press" and t < 3.0:
        script(t, dt, np.linalg.norm(data.sensor("liver_probe_force").data))
        plugin.step()
        t += dt
        heights.append(data.geom_xpos[tip, 2])
        forces.append(np.linalg.norm(data.sensor("liver_probe_force").data))
        phases.append(script.phase)
    heights = np.asarray(heights)
    first = int(np.argmax(np.asarray(forces) > 0))
    return heights - heights[first], np.asarray(forces), np.asarray(phases)


def test_press_past_the_tip_radius_is_smooth(trace):
    depth, forces, phases = trace
    press = np.flatnonzero((forces > 0) & (phases == "press"))
    assert press.size and depth[press[-1]] < -R                   # deeper than the tip's radius
    steps = np.diff(forces[press])
    assert steps.min() > -0.01 * np.median(steps), f"the force fell by {-steps.min():.3g} N"
    assert steps.max() <= 4.0 * np.median(steps), (steps.max(), np.median(steps))
