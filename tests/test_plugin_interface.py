"""The plugin's structure: the organ interface it relies on, its public names, its kernels."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

import mjbem.plugin as plugin_pkg
from mjbem.plugin.interface import CoupledOrgan, SceneOrgan
from organ_fixtures import organ_like_organ

PLUGIN = Path(plugin_pkg.__file__).parent


def test_organ_satisfies_the_coupling_interface():
    organ = organ_like_organ(frequency=5)
    assert isinstance(organ, CoupledOrgan) and isinstance(organ, SceneOrgan)


def test_coupling_names_stay_importable():
    from mjbem.plugin import coupling

    for name in ("OrganCoupling", "Instrument", "SUPPORTED_GEOMS", "line_interval",
                 "outward_normal", "ContactPoints", "MaskedCompliance", "solve_contacts",
                 "implicit_forces", "CONTACT_MARGIN", "ONSET_TOLERANCE", "ContactSolution"):
        assert hasattr(coupling, name), name


def test_plugin_reaches_the_organ_through_its_interface_only():
    """No duck-typing probes of the organ (hasattr / getattr on it) and no private fields of
    other plugin objects read across modules (the coupling's own ``_`` names aside)."""
    for path in PLUGIN.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                    and node.func.id in ("hasattr", "getattr"):
                target = ast.unparse(node.args[0])
                assert "organ" not in target, f"{path.name}:{node.lineno}: {ast.unparse(node)}"
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") \
                    and not node.attr.startswith("__"):
                owner = ast.unparse(node.value)
                assert owner in ("self", "cls") or owner.isidentifier() and owner in (
                    "kernels", "solve_kernels", "mujoco", "np"), \
                    f"{path.name}:{node.lineno}: reads {owner}.{node.attr}"


def test_kernels_are_module_level_and_cached():
    """Every compiled kernel of the plugin is a module-level ``njit(cache=True)`` function (a
    kernel defined inside a function recompiles in every process)."""
    for path in PLUGIN.glob("*.py"):
        tree = ast.parse(path.read_text())
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if not isinstance(node, ast.FunctionDef):
                continue
            for dec in node.decorator_list:
                text = ast.unparse(dec)
                if "njit" in text or "jit" in text:
                    assert id(node) in top, f"{path.name}: {node.name} is not at module level"
                    assert "cache=True" in text, f"{path.name}: {node.name} is not cached"


def test_capacitance_matrix_is_symmetric_product_of_the_compliance():
    """``A = Y X Y^T`` of the compiled gather against the dense blocks of the contact
    compliance (both products now walk one list of the constraints' entries)."""
    from mjbem.plugin.compliance import MaskedCompliance
    from mjbem.plugin.points import ContactPoints

    organ = organ_like_organ(frequency=5)
    s = organ.surfaces
    pts = ContactPoints.refined(s.coarse.vertices, s.coarse.faces)
    C = MaskedCompliance.of_organ(organ, pts)
    rng = np.random.default_rng(3)
    ids = np.flatnonzero(~C.held)[rng.choice(int((~C.held).sum()), 12, replace=False)]
    e = rng.normal(size=(12, 3))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    A = C.constraint_matrix(ids, e)
    B = C.block(ids, ids).reshape(12, 3, 12, 3)
    ref = np.einsum("pa,paqb,qb->pq", e, B, e)
    assert np.abs(A - ref).max() < 1e-9 * np.abs(ref).max()
