"""Organ dynamics step (forces -> mask -> BEM -> targets -> springs) and render map, liver model.

The liver of ``models/liver`` (1200 coarse vertices), with a particle surface of density rho and
its ~24 000-vertex render mesh. Each timed step applies a new contact force at a random free
particle (so the targets are recomputed every step: the worst case), then steps the organ.
"""

from __future__ import annotations

import os

import numpy as np

from mjbem.bench import median_time
from mjbem.constants import DEFAULT_MASK_SCALE

#: The paper's overall time per step for its ~1200-vertex model (Table 2), ms.
PAPER_OVERALL_MS = 4.17
DT = 1e-3  # s


def add_arguments(parser) -> None:
    parser.add_argument("--model", default="liver")
    parser.add_argument("--particle-density", type=float, default=2.5)
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--quick", action="store_true", help="kidney, 200 repeats")


def random_contact_step(organ, repeats: int, dt: float = DT):
    """The benchmark's organ step: a new 0.5 N contact force at a random free particle (one of
    ``repeats`` drawn with seed 0; particles on faces touching the held region are left out),
    then ``organ.step(dt)``, so the targets are recomputed every step (the worst case).

    Returns
    -------
    step : callable
        One step; successive calls cycle through the drawn particles.
    picks : (repeats,) int
        The particles.
    force : (3,) float
        The force (N).
    state : dict
        ``{"i": calls so far}`` (shared with ``step``).
    """
    faces = np.asarray(organ.surfaces.coarse.faces)
    free = np.flatnonzero(~organ.fixed[faces[organ.surfaces.particles.face]].any(axis=1))
    picks = np.random.default_rng(0).choice(free, repeats)
    force = np.array([0.0, 0.0, -0.5])
    state = {"i": 0}

    def step():
        organ.clear_forces()
        organ.apply_forces(force, particles=[picks[state["i"] % repeats]])
        state["i"] += 1
        organ.step(dt)

    return step, picks, force, state


def main(args) -> int:
    os.environ.setdefault("MJBEM_QUIET", "1")
    from mjbem.organ.organ import Organ

    model, repeats = ("kidney", 200) if args.quick else (args.model, args.repeats)
    organ = Organ.from_model(model, particle_density=args.particle_density, mask_scale=DEFAULT_MASK_SCALE)
    step, picks, force, state = random_contact_step(organ, repeats, DT)

    # Parts of the step, each on its own, cycling through the same random contact points (so
    # that the operator rows come from memory, as in a real step, not from the cache).
    corners = organ.surfaces.coarse.faces[organ.surfaces.particles.face[picks]]
    nodal = np.repeat(force[None] / 3, 3, axis=0)
    spread = [organ.mask.spread(c, nodal) for c in corners[:64]]
    springs = organ.springs
    x, v = organ.particle_positions.copy(), organ.particle_velocities.copy()
    targets = organ.particle_targets.copy()
    response = organ.response
    u_free = response.free_displacement(corners[0], nodal).reshape(-1, 3)
    out = np.empty_like(targets)

    def cycling(fn):
        def call():
            fn(state["i"] % repeats)
            state["i"] += 1
        return call

    step()  # warm up
    total = median_time(step, repeats)
    mask = median_time(cycling(lambda i: organ.mask.spread(corners[i], nodal)), repeats)
    product = median_time(cycling(lambda i: response.free_displacement(corners[i], nodal)), repeats)
    unmasked = median_time(cycling(lambda i: organ.compliance.free_displacement(*spread[i % 64])), repeats)
    to_particles = median_time(lambda: organ.targets_for(u_free, out=out), repeats)
    spring = median_time(lambda: springs.step(x, v, targets, DT, out=(x, v)), repeats)
    render = median_time(organ.render_vertices, max(20, repeats // 20))
    organ.reset()
    rest = median_time(lambda: organ.step(DT), repeats)
    support = int(np.mean([len(s[0]) for s in spread]))

    n_render = len(organ.surfaces.fine.vertices)
    print(f"organ dynamics, {model}: {organ.n_vertices} coarse vertices, {organ.n_particles} particles, "
          f"{n_render} render vertices; mask scale {DEFAULT_MASK_SCALE}, dt {DT} s")
    print(f"  one dynamics step, new contact force each step: {total * 1e6:7.1f} us "
          f"(the paper's overall step: {PAPER_OVERALL_MS} ms)")
    print(f"    BEM product, mask folded in (3 contact vertices' rows)  {product * 1e6:7.1f} us")
    print(f"      (spreading first, then the product over the {support}-vertex mask support: "
          f"{mask * 1e6:.1f} + {unmasked * 1e6:.1f} us)")
    print(f"    coarse -> particle targets                             {to_particles * 1e6:7.1f} us")
    print(f"    spring-damper update (exact)                           {spring * 1e6:7.1f} us")
    print(f"  render map (particles -> {n_render} render vertices), on demand: {render * 1e3:.2f} ms")
    print(f"  untouched organ at rest: {rest * 1e6:.1f} us per step")
    return 0
