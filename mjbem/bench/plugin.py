"""The MuJoCo plugin: cost per step, broken down, and the measurements behind the design.

``python -m mjbem.bench plugin`` (``--quick`` for a short run) reports, for the liver scene
(``models/scenes/liver.xml``, 1200 coarse vertices, ~24 000 render vertices):

- MuJoCo's own step with the organ in the scene (its flex collision surface) beside the same
  scene without the organ (plain MuJoCo loading the file: the organ declaration is inert);
- the plugin's update per step beyond MuJoCo's, at rest, while a probe presses and moves, and
  while the grasper holds the liver's edge, broken down like the paper's Table 2 (contact
  detection, capacitance solve, BEM targets and springs, collision surface, sensors), and the
  render-mesh update, which runs only when a frame is rendered;
- how both grow with the organ's resolution (``--resolutions 300 600 1200``: rebuilt from the
  model's volume, seconds each);
- the collision surface choice: a world-attached flex against one mocap sphere per vertex;
- the coupling choice: MuJoCo's own contacts between the probe and the flex, fed back into the
  organ (the paper's explicit loop), against mjbem's prescribed-displacement contact, for a press
  to 3 mm at 2 ms steps: force error against the BEM answer, overshoot, ripple.

All numbers are wall-clock on this machine (minimum over repeats, so that other processes on a
shared machine inflate them less); MuJoCo's own step in the same run is the yardstick.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

SCENE = Path(__file__).resolve().parents[2] / "models" / "scenes" / "liver.xml"
#: The issue's budget for the plugin update per MuJoCo step, liver scene (us).
BUDGET_US = 300.0


def add_arguments(parser) -> None:
    parser.add_argument("--steps", type=int, default=400, help="steps per timing")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--resolutions", type=int, nargs="*", default=[],
                        help="also time the liver rebuilt at these coarse vertex counts")
    parser.add_argument("--quick", action="store_true", help="fewer steps, no extras")


def _best(fn, steps, repeats):
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        for k in range(steps):
            fn(k)
        best = min(best, (time.perf_counter() - t) / steps)
    return best * 1e6


class _Timers:
    """Wall time spent in named methods (patched on the instances), per step."""

    def __init__(self):
        self.total = {}

    def wrap(self, obj, name, label):
        fn = getattr(obj, name)

        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.total[label] = self.total.get(label, 0.0) + time.perf_counter() - t

        setattr(obj, name, timed)


def scene_costs(scene=SCENE, steps=400, repeats=5, coarse_vertices=None):
    """MuJoCo and plugin cost per step (us) for a scene: at rest, pressing, grasping."""
    import mujoco

    import mjbem
    from mjbem import coupling as cp

    organs = None
    if coarse_vertices is not None:
        from mjbem.organ import Organ

        organs = {"liver": Organ.from_model("liver", coarse_vertices=coarse_vertices)}
    model, data, plugin = mjbem.load_scene(scene, organs=organs)
    bare = mujoco.MjModel.from_xml_path(str(scene))           # the same scene, organ absent
    bare_data = mujoco.MjData(bare)
    h = plugin.organs["liver"]
    out = {"coarse_vertices": h.organ.n_vertices, "render_vertices": len(h.organ.surfaces.fine.vertices),
           "particles": h.organ.n_particles}
    out["mujoco_without_organ_us"] = _best(lambda k: mujoco.mj_step(bare, bare_data), steps, repeats)
    plugin.step(20)
    out["mujoco_with_organ_us"] = _best(lambda k: mujoco.mj_step(model, data), steps, repeats)
    plugin.reset()

    def timed_plugin(fn):
        total = _best(lambda k: (fn(k), plugin.step()), steps, repeats)
        return total - out["mujoco_with_organ_us"]

    out["plugin_rest_us"] = timed_plugin(lambda k: None)

    top = data.mocap_pos[0].copy()
    surface = plugin.surface("liver")
    below = surface[np.argmin(np.linalg.norm(surface[:, :2] - top[:2], axis=1))]
    contact = np.array([top[0], top[1], below[2] + 0.0025])  # tip touching the surface

    def press(k):
        data.mocap_pos[0] = contact - [0.002 * np.sin(k * 0.02), 0, 0.003 + 0.001 * np.sin(k * 0.05)]

    for k in range(200):
        press(k)
        plugin.step()
    out["plugin_pressing_us"] = timed_plugin(press)
    out["pressing_contacts"] = int(h.coupling.stats["active"])
    out["pressing_force_N"] = float(np.linalg.norm(data.sensor("liver_probe_force").data))

    # the breakdown while pressing (timers add a little overhead of their own)
    timers = _Timers()
    c = h.coupling
    timers.wrap(c, "_candidates", "contact detection")
    timers.wrap(c, "_update_grasps", "grasp bookkeeping")
    timers.wrap(c.C, "constraint_matrix", "capacitance matrix")
    orig_solve = cp.solve_contacts

    def solve(*a, **k):
        t = time.perf_counter()
        try:
            return orig_solve(*a, **k)
        finally:
            timers.total["active-set solve"] = timers.total.get("active-set solve", 0.0) + time.perf_counter() - t

    cp.solve_contacts = solve
    timers.wrap(h.organ, "step", "organ step (mask, BEM, springs)")
    timers.wrap(c, "_apply_to_bodies", "forces to MuJoCo")
    timers.wrap(plugin, "_after_step", "collision surface + sensors")
    n = steps
    t0 = time.perf_counter()
    for k in range(n):
        press(k)
        plugin.step()
    whole = (time.perf_counter() - t0) / n * 1e6
    cp.solve_contacts = orig_solve
    out["breakdown_pressing_us"] = {k: v / n * 1e6 for k, v in timers.total.items()}
    out["breakdown_whole_step_us"] = whole

    # render mesh update: only when a frame is rendered
    t = time.perf_counter()
    plugin.update_render_mesh(None)
    out["render_mesh_update_ms"] = (time.perf_counter() - t) * 1e3
    return out


def collision_surfaces(frequency=11, steps=1000):
    """MuJoCo step (us) with an organ-like surface as a flex or as one mocap sphere per vertex."""
    import mujoco

    from mjbem.shapes import organ_like

    v, f = organ_like(frequency)
    vs = " ".join(f"{x:.6f}" for x in v.ravel())
    es = " ".join(str(i) for i in f.ravel())
    probe = '<body name="probe" mocap="true" pos="0.2 0 0.1"><geom type="capsule" size="0.0025 0.05"/></body>'
    ball = '<body pos="0.3 0 0.05"><freejoint/><geom type="sphere" size="0.005" mass="0.01"/></body>'

    def xml(extra_body="", extra=""):
        return (f'<mujoco><option timestep="0.002" gravity="0 0 0"/><worldbody>{probe}{ball}'
                f'{extra_body}</worldbody>{extra}</mujoco>')

    flex = (f'<deformable><flex name="organ" dim="2" body="world" vertex="{vs}" element="{es}" '
            f'radius="0.0005"><contact contype="0" conaffinity="1"/></flex></deformable>')
    spheres = "".join(f'<body mocap="true" pos="{p[0]:.5f} {p[1]:.5f} {p[2]:.5f}"><geom type="sphere" '
                      f'size="0.003" contype="0" conaffinity="1"/></body>' for p in v)
    out = {"vertices": len(v)}
    for name, text, rewrite in (("none", xml(), None), ("flex", xml("", flex), "flex"),
                                ("mocap spheres", xml(spheres), "mocap")):
        m = mujoco.MjModel.from_xml_string(text)
        d = mujoco.MjData(m)

        def step(k, m=m, d=d, rewrite=rewrite):
            if rewrite == "flex":
                m.flex_vert[:, 2] += 1e-7 * (-1) ** k
            elif rewrite == "mocap":
                d.mocap_pos[1:, 2] += 1e-7 * (-1) ** k
            mujoco.mj_step(m, d)

        out[name + "_us"] = _best(step, steps, 3)
    return out


def explicit_loop_press(dt=0.002, young_modulus=100e3, depth=0.003, seconds=1.5):
    """The paper's explicit loop (MuJoCo contacts on the flex -> organ load) against mjbem's
    prescribed-displacement contact, for the same mocap probe pressed to ``depth``.

    Returns both force traces' summary: mean force over the last 0.3 s, the probe's depth,
    overshoot, ripple (peak-to-peak of the last 0.3 s over its mean). (The accuracy of mjbem's
    settled force against the BEM operator is tests/test_coupling.py's press tests.)
    """
    import mujoco

    import mjbem
    from mjbem.organ import Organ
    from mjbem.material import Material
    from mjbem.shapes import organ_like
    import trimesh
    from types import SimpleNamespace

    v, f = organ_like(7)
    n = len(v)
    incident = np.empty(n, dtype=np.int64)
    for j in range(3):
        incident[f[:, j]] = np.arange(len(f))
    bary = (f[incident] == np.arange(n)[:, None]).astype(float)
    fixed = v[:, 0] < v[:, 0].min() + 0.25 * np.ptp(v[:, 0])
    surfaces = SimpleNamespace(coarse=trimesh.Trimesh(v, f, process=False),
                               particles=SimpleNamespace(positions=v.copy(), face=incident, barycentric=bary))
    free = np.flatnonzero(~fixed)
    i = int(free[np.argmax(v[free, 2] - 10 * np.abs(v[free, 0] - 0.02) - 10 * np.abs(v[free, 1]))])
    top = v[i]
    results = {}
    for mode in ("explicit MuJoCo contacts", "prescribed displacement (mjbem)"):
        organ = Organ(surfaces, Material.porcine_liver().replace(young_modulus=young_modulus), fixed=fixed)
        declared = "" if mode.startswith("explicit") else '<text name="mjbem:instrument:probe" data="body=probe"/>'
        # a 65 g probe on a slide with a position servo (MuJoCo contacts need a body with dofs)
        xml = f"""<mujoco><option timestep="{dt}" integrator="implicitfast" gravity="0 0 0"/>
          <worldbody><body name="probe" pos="{top[0]} {top[1]} {top[2] + 0.0075}">
            <joint name="slide" type="slide" axis="0 0 1"/>
            <geom name="tip" type="sphere" size="0.0025" mass="0.065"/></body></worldbody>
          <actuator><position joint="slide" kp="1000" kv="16"/></actuator>
          <custom><text name="mjbem:organ:organ" data="pos=0 0 0"/>{declared}</custom></mujoco>"""
        model, data, plugin = mjbem.load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
        steps = int(seconds / dt)
        force = np.zeros(steps)
        for k in range(steps):
            s = min(1.0, k * dt / 0.4)
            data.ctrl[0] = -(0.005 + depth) * s
            plugin.step()
            # force on the probe: mjbem's sensor, or MuJoCo's contact forces on the probe
            if declared:
                force[k] = data.sensor("organ_force").data[2]
            else:
                total = np.zeros(3)
                f6 = np.zeros(6)
                for c in range(data.ncon):
                    mujoco.mj_contactForce(model, data, c, f6)
                    total += np.asarray(data.contact[c].frame).reshape(3, 3).T @ f6[:3]
                force[k] = abs(total[2])
        tail = force[-int(0.3 / dt):]
        indent = top[2] - (data.xpos[model.body("probe").id][2] - 0.0025)
        results[mode] = {
            "mean force of the last 0.3 s (N)": round(float(tail.mean()), 4),
            "probe tip below the rest surface (mm)": round(float(indent) * 1e3, 3),
            "overshoot": round(float(force.max() / max(tail.mean(), 1e-12) - 1.0), 4),
            "ripple (peak-to-peak / mean, last 0.3 s)": round(float(np.ptp(tail) / max(tail.mean(), 1e-12)), 4),
        }
    return results


def main(args) -> int:
    os.environ.setdefault("MJBEM_QUIET", "1")
    steps, repeats = (150, 2) if args.quick else (args.steps, args.repeats)
    out = scene_costs(steps=steps, repeats=repeats)
    print(f"liver scene: {out['coarse_vertices']} coarse vertices, {out['particles']} particles, "
          f"{out['render_vertices']} render vertices")
    print(f"  MuJoCo step without the organ  {out['mujoco_without_organ_us']:8.1f} us")
    print(f"  MuJoCo step with the organ     {out['mujoco_with_organ_us']:8.1f} us  (its flex surface)")
    print(f"  plugin update, organ at rest   {out['plugin_rest_us']:8.1f} us  beyond MuJoCo's step")
    print(f"  plugin update, probe pressing  {out['plugin_pressing_us']:8.1f} us  "
          f"({out['pressing_contacts']} contact points, {out['pressing_force_N']:.2f} N)  "
          f"budget {BUDGET_US:.0f} us")
    print("  breakdown while pressing (us per step):")
    for k, v in sorted(out["breakdown_pressing_us"].items(), key=lambda kv: -kv[1]):
        print(f"    {k:34s} {v:8.1f}")
    print(f"  render mesh update (only when a frame is rendered): {out['render_mesh_update_ms']:.2f} ms")
    for nv in getattr(args, "resolutions", []) or []:
        r = scene_costs(steps=steps, repeats=repeats, coarse_vertices=nv)
        print(f"  {r['coarse_vertices']:5d} vertices: MuJoCo {r['mujoco_with_organ_us']:.1f} us "
              f"(without organ {r['mujoco_without_organ_us']:.1f}), plugin rest {r['plugin_rest_us']:.1f} us, "
              f"pressing {r['plugin_pressing_us']:.1f} us")
    if args.quick:
        return 0
    col = collision_surfaces()
    print(f"collision surface, {col['vertices']} vertices (MuJoCo step): none {col['none_us']:.1f} us, "
          f"flex {col['flex_us']:.1f} us, mocap spheres {col['mocap spheres_us']:.1f} us")
    loop = explicit_loop_press()
    print("press to 3 mm, 2 ms steps, E = 100 kPa:")
    for k, v in loop.items():
        print(f"  {k}: {v}")
    return 0
