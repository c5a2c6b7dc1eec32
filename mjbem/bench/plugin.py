"""The MuJoCo plugin: cost per step, broken down, and the measurements behind the design.

``python -m mjbem.bench plugin`` (``--quick`` for a short run) reports, for the liver scene
(``models/scenes/liver.xml``, 1200 coarse vertices, ~24 000 render vertices):

- MuJoCo's own step with the organ in the scene (its flex collision surface) beside the same
  scene without the organ (plain MuJoCo loading the file: the organ declaration is inert);
- the plugin's update per step beyond MuJoCo's, at rest, while a probe presses and moves, and
  while the grasper holds the liver's edge, broken down like the paper's Table 2 (contact
  detection, capacitance solve, BEM targets and springs, collision surface, sensors), and the
  render-mesh update, which runs only when a frame is rendered;
- how both grow with the organ's resolution (``--resolutions 300 600 1200 2400`` by default:
  rebuilt from the model's volume; a resolution whose BEM operator is not cached takes minutes);
- "model only what a scene needs": an untouched organ at rest, the render mesh updated only
  when a frame is rendered, MuJoCo's step with and without the 24k-vertex render mesh (it does
  not collide), and a scene with its organ declaration removed;
- the collision surface choice: a world-attached flex against one mocap sphere per vertex;
- the coupling choice: MuJoCo's own contacts between the probe and the flex, fed back into the
  organ (the paper's explicit loop), against mjbem's prescribed-displacement contact, for a press
  to 3 mm at 2 ms steps: force error against the BEM answer, overshoot, ripple.

All numbers are wall-clock medians per step on this machine (robust to other processes on a
shared machine); MuJoCo's own step in the same run is the yardstick.
"""

from __future__ import annotations

import os
import time

import numpy as np

from mjbem.models import MODELS_DIR

SCENE = MODELS_DIR / "scenes" / "liver.xml"
#: The issue's budget for the plugin update per MuJoCo step, liver scene (us).
BUDGET_US = 300.0


#: Rows of the breakdown, in the paper's Table 2 order (plugin timings, per step).
TABLE2 = ("contact detection", "capacitance solve", "BEM product", "springs",
          "collision surface update", "sensors", "forces to MuJoCo")
#: Default resolutions (coarse vertices) of the scaling table.
RESOLUTIONS = (300, 600, 1200, 2400)


def add_arguments(parser) -> None:
    parser.add_argument("--steps", type=int, default=1500, help="steps per timing")
    parser.add_argument("--resolutions", type=int, nargs="*", default=None,
                        help=f"coarse vertex counts of the scaling table (default {RESOLUTIONS}; "
                             "a resolution not in the BEM cache takes minutes to build)")
    parser.add_argument("--quick", action="store_true", help="fewer steps, no extras")


def _median_us(fn, steps):
    """Median wall time of ``fn()`` over ``steps`` calls (us): robust to other processes on a
    shared machine (a mean or a total would count their preemptions)."""
    t = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        t0 = clock()
        fn()
        t[k] = clock() - t0
    return float(np.median(t)) * 1e6


def _press_motion(plugin, data):
    """A probe lowered from 5 mm above the liver's right lobe, then pressing 3 +- 1 mm into it
    and sliding 2 mm sideways: a function that sets the mocap target for the next step (the
    motion is continuous: a jump back to its start would be a new onset, see the coupling's
    inside test)."""
    plugin.reset()
    plugin.step()
    top = data.mocap_pos[0].copy()
    contact = np.array([top[0], top[1], _surface_below(plugin, top) + 0.0025])  # tip touching
    counter = [0]

    def press():
        k = counter[0]
        counter[0] += 1
        ramp = min(1.0, k / 100.0)       # from 5 mm above down to the press in 100 steps
        data.mocap_pos[0] = contact - [0.002 * np.sin(k * 0.02) * ramp, 0,
                                       (0.008 + 0.001 * np.sin(k * 0.05)) * ramp - 0.005]

    return press


def _surface_below(plugin, point):
    """Height (m, world) of the liver's rest surface straight below ``point``: the highest point
    under it of the coarse triangles whose vertical projection contains it (a vertical ray's
    first hit; plain NumPy, no spatial index: trimesh's ray intersector needs ``rtree``)."""
    h = plugin.organs["liver"]
    coarse = h.organ.surfaces.coarse
    tri = h.coupling.to_world(np.asarray(coarse.vertices))[np.asarray(coarse.faces)]  # (F, 3, 3)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    q = np.asarray(point, dtype=float)[:2] - a[:, :2]
    den = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
    ok = np.abs(den) > 0                                   # triangles seen edge-on from above: none
    den = np.where(ok, den, 1.0)
    u = (q[:, 0] * e2[:, 1] - e2[:, 0] * q[:, 1]) / den
    v = (e1[:, 0] * q[:, 1] - q[:, 0] * e1[:, 1]) / den
    z = a[:, 2] + u * e1[:, 2] + v * e2[:, 2]
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (z <= point[2])
    if not hit.any():
        raise ValueError(f"no organ surface below {point}")
    return float(z[hit].max())


def _organ_without_render(organ):
    """The same organ (same compliance, shared) with no render mesh."""
    from types import SimpleNamespace

    from mjbem.organ.organ import Organ

    s = organ.surfaces
    surfaces = SimpleNamespace(coarse=s.coarse, particles=s.particles, fine=None)
    return Organ(surfaces, organ.material, fixed=organ.fixed, compliance=organ.compliance)


def _without_organs(scene):
    """The scene's spec with its organ declarations removed (instruments stay)."""
    import mujoco

    from mjbem.plugin.scene import ORGAN_PREFIX, spec_from_file

    spec = spec_from_file(scene)
    for text in list(spec.texts):
        if text.name.startswith(ORGAN_PREFIX):
            spec.delete(text)
    return spec


def scene_costs(scene=SCENE, steps=1500, coarse_vertices=None, organ=None):
    """MuJoCo and plugin cost per step (us, medians) for the liver scene: at rest, pressing,
    with the Table 2 breakdown while pressing; the render-mesh update per rendered frame."""
    import mujoco

    import mjbem

    if organ is None and coarse_vertices is not None:
        from mjbem.organ.organ import Organ

        organ = Organ.from_model("liver", coarse_vertices=coarse_vertices)
    model, data, plugin = mjbem.load_scene(scene, organs=None if organ is None else {"liver": organ})
    from mjbem.plugin.scene import quiet_compile

    bare = quiet_compile(_without_organs(scene))             # the same scene, organ absent
    bare_data = mujoco.MjData(bare)
    h = plugin.organs["liver"]
    out = {"coarse_vertices": h.organ.n_vertices, "particles": h.organ.n_particles,
           "render_vertices": (len(h.organ.surfaces.fine.vertices)
                               if getattr(h.organ.surfaces, "fine", None) is not None else 0),
           "contact_points": len(h.coupling.points)}
    short = max(200, steps // 3)
    out["mujoco_without_organ_us"] = _median_us(lambda: mujoco.mj_step(bare, bare_data), short)
    plugin.step(20)
    out["mujoco_with_organ_us"] = _median_us(lambda: mujoco.mj_step(model, data), short)
    plugin.reset()
    plugin.step(20)
    beyond = np.empty(short)
    clock = time.perf_counter
    for k in range(short):                       # per step: plugin.step less its MuJoCo part
        t0 = clock()
        plugin.step()
        beyond[k] = clock() - t0 - plugin.timings["mujoco"]
    out["plugin_rest_us"] = float(np.median(beyond)) * 1e6
    out["organ_at_rest"] = bool(h.organ.at_rest)

    press = _press_motion(plugin, data)
    for _ in range(200):
        press()
        plugin.step()
    rows = {k: np.empty(steps) for k in ("total", "mujoco", *TABLE2)}
    mesh_before = model.mesh_vert.copy()
    for k in range(steps):
        press()
        t0 = clock()
        plugin.step()
        rows["total"][k] = clock() - t0
        rows["mujoco"][k] = plugin.timings["mujoco"]
        parts = {**h.coupling.timings, **h.timings}
        for name in TABLE2:
            rows[name][k] = parts.get(name, 0.0)
    med = {k: float(np.median(v)) * 1e6 for k, v in rows.items()}
    out["plugin_pressing_us"] = float(np.median(rows["total"] - rows["mujoco"])) * 1e6
    out["mujoco_in_pressing_us"] = med["mujoco"]
    out["breakdown_pressing_us"] = {k: med[k] for k in TABLE2}
    out["pressing_contacts"] = int(h.coupling.stats["active"])
    out["pressing_candidates"] = int(h.coupling.stats["candidates"])
    out["pressing_force_N"] = float(np.linalg.norm(data.sensor("liver_probe_force").data))
    out["render_mesh_untouched_by_steps"] = bool(np.array_equal(model.mesh_vert, mesh_before))

    # render mesh update: only when a frame is rendered (here without a GL context)
    if h.mesh_id >= 0:
        t = clock()
        plugin.update_render_mesh(None)                 # the first one builds its incidence
        out["render_mesh_first_ms"] = (clock() - t) * 1e3
        frames = []
        for _ in range(5):                              # then one frame after each step
            press()
            plugin.step()
            t = clock()
            plugin.update_render_mesh(None)
            frames.append(clock() - t)
        out["render_mesh_update_ms"] = float(np.median(frames)) * 1e3
        t = clock()
        again = plugin.update_render_mesh(None)
        out["render_mesh_repeat_us"] = (clock() - t) * 1e6
        out["render_mesh_repeat_updated"] = bool(again)
    return out


def scene_needs(scene=SCENE, steps=600, organ=None):
    """"Model only what a scene needs": MuJoCo's step with the organ's 24k-vertex render mesh
    against the same organ without one (the collision surface is the flex of the coarse mesh
    only), and the plugin with no organ declared (instruments only) against plain MuJoCo."""
    import mujoco

    import mjbem
    from mjbem.organ.organ import Organ

    organ = organ or Organ.from_model("liver")
    out = {}
    for label, o in (("with render mesh", organ), ("without render mesh", _organ_without_render(organ))):
        model, data, plugin = mjbem.load_scene(scene, organs={"liver": o})
        plugin.step(20)
        out[f"mujoco_{label}_us"] = _median_us(lambda: mujoco.mj_step(model, data), steps)
        out[f"mesh_vertices_{label}"] = int(model.nmeshvert)
    model, data, plugin = mjbem.load_scene(_without_organs(scene))
    out["organs_declared_without"] = len(plugin.organs)
    out["mujoco_no_organ_us"] = _median_us(lambda: mujoco.mj_step(model, data), steps)
    out["plugin_no_organ_us"] = _median_us(plugin.step, steps) - out["mujoco_no_organ_us"]
    return out


def collision_surfaces(frequency=11, steps=1000):
    """MuJoCo step (us) with an organ-like surface as a flex or as one mocap sphere per vertex."""
    import mujoco

    from mjbem.surfaces.shapes import organ_like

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

        counter = iter(range(10 ** 9))
        out[name + "_us"] = _median_us(lambda step=step: step(next(counter)), steps)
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
    from mjbem.organ.organ import Organ
    from mjbem.organ.material import Material
    from mjbem.surfaces.shapes import organ_like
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


def _print_costs(out) -> None:
    print(f"liver scene: {out['coarse_vertices']} coarse vertices, {out['particles']} particles, "
          f"{out['contact_points']} contact points, {out['render_vertices']} render vertices")
    print(f"  MuJoCo step without the organ  {out['mujoco_without_organ_us']:8.1f} us  "
          "(plain MuJoCo loading the scene: the organ declaration is inert)")
    print(f"  MuJoCo step with the organ     {out['mujoco_with_organ_us']:8.1f} us  (its flex "
          "collision surface)")
    print(f"  plugin update, organ at rest   {out['plugin_rest_us']:8.1f} us  beyond MuJoCo's step "
          f"(organ at rest: {out['organ_at_rest']})")
    verdict = "within" if out["plugin_pressing_us"] < BUDGET_US else "OVER"
    print(f"  plugin update, probe pressing  {out['plugin_pressing_us']:8.1f} us  beyond MuJoCo's "
          f"step ({out['mujoco_in_pressing_us']:.1f} us); {verdict} the {BUDGET_US:.0f} us budget; "
          f"{out['pressing_contacts']} active of {out['pressing_candidates']} candidate points, "
          f"{out['pressing_force_N']:.2f} N")
    print("  breakdown while pressing (median us per step, the paper's Table 2 rows):")
    for k in TABLE2:
        print(f"    {k:28s} {out['breakdown_pressing_us'][k]:8.1f}")
    print(f"    {'(sum of the rows)':28s} {sum(out['breakdown_pressing_us'].values()):8.1f}")
    if "render_mesh_update_ms" in out:
        print(f"  render mesh: untouched by {'' if out['render_mesh_untouched_by_steps'] else 'NOT '}"
              f"the steps; update when a frame is rendered {out['render_mesh_update_ms']:.2f} ms "
              f"(first {out['render_mesh_first_ms']:.1f} ms), "
              f"again with nothing moved {out['render_mesh_repeat_us']:.1f} us "
              f"(updated: {out['render_mesh_repeat_updated']})")


def main(args) -> int:
    os.environ.setdefault("MJBEM_QUIET", "1")
    import warnings

    warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
    steps = 300 if args.quick else args.steps
    print("(wall-clock medians per step on this machine; other processes inflate them)")
    out = scene_costs(steps=steps)
    _print_costs(out)
    if args.quick:
        return 0

    needs = scene_needs(steps=max(200, steps // 3))
    print("model only what a scene needs:")
    print(f"  untouched organ at rest: {out['plugin_rest_us']:.1f} us per step beyond MuJoCo's")
    print(f"  MuJoCo step with the render mesh ({needs['mesh_vertices_with render mesh']} mesh "
          f"vertices) {needs['mujoco_with render mesh_us']:.1f} us, without it "
          f"({needs['mesh_vertices_without render mesh']}) {needs['mujoco_without render mesh_us']:.1f} us: "
          "the render mesh does not collide")
    print(f"  no organ declared ({needs['organs_declared_without']} organs): MuJoCo "
          f"{needs['mujoco_no_organ_us']:.1f} us, plugin.step beyond it {needs['plugin_no_organ_us']:.1f} us")

    resolutions = RESOLUTIONS if args.resolutions is None else args.resolutions
    if resolutions:
        print("resolution scaling (liver rebuilt from its volume; medians, us per step):")
        print(f"  {'coarse':>6s} {'points':>6s} {'MuJoCo no organ':>15s} {'MuJoCo + organ':>14s} "
              f"{'plugin rest':>11s} {'plugin press':>12s}  " + "  ".join(f"{k[:10]:>10s}" for k in TABLE2))
    for nv in resolutions:
        try:
            r = out if nv == out["coarse_vertices"] else scene_costs(steps=max(300, steps // 3),
                                                                     coarse_vertices=nv)
        except Exception as exc:  # a resolution the model cannot be rebuilt at
            print(f"  {nv:6d}: failed: {exc}")
            continue
        print(f"  {r['coarse_vertices']:6d} {r['contact_points']:6d} {r['mujoco_without_organ_us']:15.1f} "
              f"{r['mujoco_with_organ_us']:14.1f} {r['plugin_rest_us']:11.1f} {r['plugin_pressing_us']:12.1f}  "
              + "  ".join(f"{r['breakdown_pressing_us'][k]:10.1f}" for k in TABLE2))

    col = collision_surfaces()
    print(f"collision surface, {col['vertices']} vertices (MuJoCo step): none {col['none_us']:.1f} us, "
          f"flex {col['flex_us']:.1f} us, mocap spheres {col['mocap spheres_us']:.1f} us")
    loop = explicit_loop_press()
    print("press to 3 mm, 2 ms steps, E = 100 kPa:")
    for k, v in loop.items():
        print(f"  {k}: {v}")
    return 0
