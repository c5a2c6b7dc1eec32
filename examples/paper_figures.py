"""Reproduce Zhu & Gu (2012) Figs. 8 and 9: viscous recovery, vibration modes, and creep.

Fig. 8: three organs with the same E and nu but low, medium and high viscosity (spring damping
``d``) are pressed with the same force until at rest, then released: the least viscous springs
back (and overshoots), the most viscous creeps back slowly.

Fig. 9: vibration after release for several stiffness values ``k`` (chart 1), damping values
``d`` (chart 2) and both together (chart 3); and (chart 4) an organ pressed at a constant depth:
the force it pushes back with grows smoothly to its maximum as the tissue creeps, fastest for the
least viscous organ.

The spring parameters are given in SI, per unit particle mass (``k`` in 1/s^2, ``d`` in 1/s); the
paper's dimensionless values map to them with a 0.1 s time unit (``k = k_paper / 0.01 s^2``,
``d = d_paper / 0.1 s``; see :mod:`mjbem.organ.material`). The organ is ``models/kidney`` (held at its
hilum and posterior surface) when that folder has been built (``python -m mjbem.models``), else
:func:`mjbem.surfaces.shapes.organ_like` (a 15 cm kidney-like body) through
:func:`mjbem.surfaces.build.from_mesh`, lying on a support (its lowest 15 % held). It is pressed on
its top, straight down.

Usage::

    python examples/paper_figures.py                  # kidney or ~500 coarse vertices, dt 2 ms
    python examples/paper_figures.py --quick          # 120 coarse vertices, dt 10 ms: seconds
    python examples/paper_figures.py --model liver
    python examples/paper_figures.py --out some/dir
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

from mjbem._optional import require
from mjbem.organ.material import Material
from mjbem.organ.organ import Organ
from mjbem.surfaces.shapes import organ_like

#: Organ length (m) and the fraction of its height, from the bottom, that is held (it lies on a
#: support, like the kidney under the liver's edge in the paper's Fig. 11).
SIZE = 0.15
HELD_FRACTION = 0.15
#: The press: force (N) and depth (m).
FORCE = np.array([0.0, 0.0, -2.0])
DEPTH = 3e-3
#: Spring parameters in SI, per unit particle mass: k (1/s^2), d (1/s). K_REF is the paper's
#: k = 0.4 (the liver preset); the paper's d range 0.3-0.8 is 3-8 1/s.
LIVER = Material.porcine_liver()
K_REF = 40.0
FIG8_DAMPING = {"low viscosity": 4.0, "medium viscosity": 12.0, "high viscosity": 40.0}
CHART1_STIFFNESS = (20.0, 40.0, 60.0)            # paper k 0.2, 0.4, 0.6; d = 3 /s (paper 0.3)
CHART2_DAMPING = (3.0, 5.5, 8.0)                 # paper d 0.3, 0.55, 0.8; k = 40 /s^2
CHART3_PAIRS = ((20.0, 8.0), (40.0, 5.5), (60.0, 3.0))
#: Fig. 8's shape snapshot, after the release (s).
SNAPSHOT_AFTER_RELEASE = 0.25
CHART4_DAMPING = (13.0, 25.0, 50.0)             # zeta 1.0, 2.0, 4.0: no overshoot


def long_axis(points) -> int:
    """Index of the horizontal axis (x or y) along which the organ is longest."""
    return int(np.argmax(np.ptp(np.asarray(points)[:, :2], axis=0)))


def test_body(frequency: int, coarse_vertices: int, particle_density: float) -> Organ:
    """:func:`mjbem.surfaces.shapes.organ_like` through :func:`mjbem.surfaces.build.from_mesh`, lying on a
    support (its lowest :data:`HELD_FRACTION` of height held)."""
    trimesh = require("trimesh", "render")
    from mjbem.surfaces.build import from_mesh

    v, f = organ_like(frequency, SIZE)
    surfaces = from_mesh(trimesh.Trimesh(v, f, process=False), coarse_vertices=coarse_vertices,
                         particle_density=particle_density)
    z = np.asarray(surfaces.coarse.vertices)[:, 2]
    fixed = z < z.min() + HELD_FRACTION * np.ptp(z)
    return Organ(surfaces, LIVER, fixed=fixed)


class Scene:
    """One organ, rebuilt with other spring parameters on demand (compliance and mask shared)."""

    def __init__(self, base: Organ):
        self.base = base
        self.surfaces = base.surfaces
        rest = base.rest_positions
        self.long = long_axis(rest)
        self.side = 1 - self.long
        # Press on the top (+z: anterior for the models of models/), straight down.
        self.contact = int(np.argmax(rest[:, 2]))

    def organ(self, stiffness: float, damping: float) -> Organ:
        material = self.base.material.replace(stiffness=stiffness, damping=damping)
        return Organ(self.surfaces, material, fixed=self.base.fixed,
                     compliance=self.base.compliance, mask=self.base.mask)

    def settle_under(self, organ: Organ, force) -> None:
        """Load and bring to rest: the exact integrator takes 0.1 s steps without trouble."""
        organ.apply_forces(force, particles=self.contact)
        for _ in range(400):
            organ.step(0.1)
            if organ.settled:
                break

    def depth(self, organ: Organ) -> float:
        """Downward displacement of the contact particle (m)."""
        return -float(organ.displacements[self.contact, 2])


def record(organ: Organ, seconds: float, dt: float, probe) -> tuple[np.ndarray, np.ndarray]:
    steps = int(round(seconds / dt))
    t = np.arange(steps + 1) * dt
    values = np.empty(steps + 1)
    values[0] = probe(organ)
    for i in range(steps):
        organ.step(dt)
        values[i + 1] = probe(organ)
    return t, values


def release_curve(scene: Scene, k: float, d: float, seconds: float, dt: float):
    organ = scene.organ(k, d)
    scene.settle_under(organ, FORCE)
    organ.clear_forces()
    return record(organ, seconds, dt, scene.depth)


def fig8(scene: Scene, dt: float, seconds: float, plt, out: pathlib.Path) -> pathlib.Path:
    fig, (ax, ax_shape) = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = {"low viscosity": "tab:brown", "medium viscosity": "goldenrod", "high viscosity": "tab:red"}
    lead, snap = 0.3, SNAPSHOT_AFTER_RELEASE
    profiles = {}
    for name, d in FIG8_DAMPING.items():
        organ = scene.organ(K_REF, d)
        scene.settle_under(organ, FORCE)
        pressed = organ.displacements
        organ.clear_forces()
        t1, first = record(organ, snap, dt, scene.depth)
        profiles[name] = (pressed, organ.displacements)
        t2, rest_of = record(organ, seconds - snap, dt, scene.depth)
        t = np.r_[-lead, t1, snap + t2[1:]]
        depth = np.r_[first[0], first, rest_of[1:]]
        zeta = d / (2 * np.sqrt(K_REF))
        ax.plot(t, 1e3 * depth, color=colours[name], label=f"{name}: d = {d:g} 1/s (zeta {zeta:.2f})")
    ax.axvline(0.0, color="0.5", lw=0.8, ls="--")
    ax.axvline(snap, color="0.7", lw=0.8, ls=":")
    ax.annotate("force removed", (0.0, 0.0), xytext=(4, 4), textcoords="offset points",
                xycoords=("data", "axes fraction"), fontsize=8, color="0.4")
    ax.set_xlabel("time after release (s)")
    ax.set_ylabel("indentation at the pressed point (mm)")
    ax.set_title(f"Fig. 8: recovery after a {abs(FORCE[2]):g} N press (k = {K_REF:g} 1/s^2)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)

    # Indentation along the top of the organ, through the pressed point: pressed, and a moment
    # after the release (where the three differ most).
    rest = scene.base.rest_positions
    a, b = scene.long, scene.side
    band = np.abs(rest[:, b] - rest[scene.contact, b]) < 0.08 * np.ptp(rest[:, b])
    top = np.flatnonzero(band & (rest[:, 2] > 0.5 * rest[:, 2].max()))
    # Mean over bins along the organ (the particles of the band are scattered across it).
    edges = np.linspace(rest[top, a].min(), rest[top, a].max(), 40)
    which = np.clip(np.digitize(rest[top, a], edges) - 1, 0, len(edges) - 2)
    count = np.bincount(which, minlength=len(edges) - 1)
    used = count > 0
    x = 1e3 * (np.bincount(which, rest[top, a], len(edges) - 1)[used] / count[used])

    def profile(u):
        return -1e3 * np.bincount(which, u[top, 2], len(edges) - 1)[used] / count[used]

    pressed = next(iter(profiles.values()))[0]
    ax_shape.plot(x, profile(pressed), color="k", ls=":", label="pressed (all three)")
    for name, (_, later) in profiles.items():
        ax_shape.plot(x, profile(later), color=colours[name], label=f"{name}, {snap:g} s after release")
    ax_shape.axhline(0.0, color="0.6", lw=1.5, label="rest")
    ax_shape.axvline(1e3 * rest[scene.contact, a], color="0.7", lw=0.8, ls="--")
    ax_shape.set_xlabel(f"{'xy'[a]} along the organ (mm)")
    ax_shape.set_ylabel("indentation of the upper surface (mm)")
    ax_shape.set_title("upper surface through the pressed point")
    ax_shape.legend(fontsize=8)
    ax_shape.grid(alpha=0.3)
    fig.tight_layout()
    path = out / "fig8_recovery.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def creep_curve(scene: Scene, d: float, seconds: float, dt: float):
    """Constant depth at the contact: the BEM target is held at DEPTH, the particles creep to
    it, and the reaction force (the elastic force of the current shape) grows."""
    organ = scene.organ(K_REF, d)
    face = organ._particle_face[scene.contact]
    vertex = int(organ._coarse_faces[face][np.argmax(organ._particle_bary[scene.contact])])
    force = organ.forces_for_displacement([vertex], [[0.0, 0.0, -DEPTH]])
    organ.apply_forces(force, vertices=[vertex])
    t, f = record(organ, seconds, dt, lambda o: float(np.linalg.norm(o.reaction_force)))
    return t, f, float(np.linalg.norm(force))


def fig9(scene: Scene, dt: float, seconds: float, plt, out: pathlib.Path) -> pathlib.Path:
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    charts = [
        ("Chart 1: stiffness k (d = 3 1/s)", [(k, 3.0, f"k = {k:g} 1/s^2") for k in CHART1_STIFFNESS]),
        (f"Chart 2: damping d (k = {K_REF:g} 1/s^2)", [(K_REF, d, f"d = {d:g} 1/s") for d in CHART2_DAMPING]),
        ("Chart 3: k and d together", [(k, d, f"k = {k:g} 1/s^2, d = {d:g} 1/s") for k, d in CHART3_PAIRS]),
    ]
    for ax, (title, runs) in zip(axes.flat[:3], charts):
        for k, d, label in runs:
            t, depth = release_curve(scene, k, d, seconds, dt)
            ax.plot(t, 1e3 * depth, label=label)
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.set_xlabel("time after release (s)")
        ax.set_ylabel("indentation at the released point (mm)")
        ax.set_title(title)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    ax = axes.flat[3]
    names = ("low viscosity", "medium viscosity", "high viscosity")
    for name, d in zip(names, CHART4_DAMPING):
        t, f, applied = creep_curve(scene, d, seconds, dt)
        ax.plot(t, f, label=f"{name}: d = {d:g} 1/s")
    ax.axhline(applied, color="0.5", lw=0.8, ls="--")
    ax.text(t[-1], applied, "static force for this depth", ha="right", va="bottom", fontsize=8, color="0.4")
    ax.set_xlabel("time since the press (s)")
    ax.set_ylabel("reaction force |F| (N)")
    ax.set_title(f"Chart 4: pressed at a constant depth of {1e3 * DEPTH:g} mm (creep)")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.suptitle("Fig. 9: vibration modes and creep of the hybrid model")
    fig.tight_layout()
    path = out / "fig9_vibration_creep.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def build_base(args) -> Organ:
    """The organ of the figures: ``--model``, else ``models/kidney`` if built, else a test body."""
    if args.model is None and not args.quick:
        from mjbem.models import MODELS_DIR

        if (MODELS_DIR / "kidney" / "organ.json").is_file():
            args.model = "kidney"
    if args.model is not None:
        return Organ.from_model(args.model, particle_density=args.particle_density)
    if args.quick:
        return test_body(frequency=8, coarse_vertices=120, particle_density=2.0)
    return test_body(frequency=16, coarse_vertices=500, particle_density=args.particle_density)


def main(argv=None) -> list[pathlib.Path]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/figures"),
                        help="output folder for the PNGs (default out/figures)")
    parser.add_argument("--quick", action="store_true",
                        help="small test body and 10 ms steps: a few seconds (for tests)")
    parser.add_argument("--model", default=None,
                        help="organ model name or folder (default: models/kidney if it exists, "
                             "else an organ-like test body)")
    parser.add_argument("--particle-density", type=float, default=3.0,
                        help="particles per coarse vertex (the paper's rho; default 3)")
    args = parser.parse_args(argv)
    matplotlib = require("matplotlib", "render")
    matplotlib.use("Agg")
    plt = require("matplotlib.pyplot", "render")
    dt, seconds = (0.01, 2.0) if args.quick else (0.002, 3.0)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    scene = Scene(build_base(args))
    paths = [fig8(scene, dt, seconds, plt, args.out), fig9(scene, dt, seconds, plt, args.out)]
    name = args.model or "organ-like test body"
    print(f"{name}: {scene.base.n_vertices} coarse vertices, {scene.base.n_particles} particles, "
          f"dt {dt * 1e3:g} ms, {time.perf_counter() - start:.1f} s")
    for path in paths:
        print(f"wrote {path}")
    return paths


if __name__ == "__main__":
    main(sys.argv[1:])
