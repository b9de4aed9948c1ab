"""The fibril-reinforced cartilage of the fe-fibril fidelity (kneefmu.knee.continuum.fibril_cartilage) as physics:
its depth functions against their closed forms, the fibre arrangement per zone on the shipped tibial cartilage, the
per-element field against the point-wise materials, a layered block in confined compression (matrix layers in
series: closed form) and in prescribed in-plane stretch (fibrils engaged: closed form), and a whole knee solve at
fe-fibril on a small mesh."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq
from skfem import MeshTri1

from knee_cases import EXTERNAL, FORCES, POSE
from kneefmu.knee.continuum.fibril_cartilage import (
    FIBRIL_E1,
    FIBRIL_E2,
    MATRIX_DEPTH_RATIO,
    N_FIBRILS,
    PRIMARY_RATIO,
    element_frames,
    fibril_cartilage,
    matrix_modulus,
    primary_angle,
)
from kneefmu.knee.continuum.materials import CARTILAGE, Composite, NeoHookean, StrainStiffeningFibre, lame_parameters
from kneefmu.knee.continuum.newton import solve_static
from kneefmu.knee.continuum.solid import SolidBody
from kneefmu.knee.continuum.tissue_outputs import ZONE_BOUNDS
from kneefmu.knee.continuum.volume_mesh import Resolution, VolumeMesh, cartilage_mesh, layered_wedges


def test_depth_functions_closed_forms():
    z = np.linspace(0.0, 1.0, 20001)
    E = matrix_modulus(z)
    assert np.trapezoid(E, z) == pytest.approx(CARTILAGE.E, rel=1e-9)          # depth average: the .osim's modulus
    assert E[-1] / E[0] == pytest.approx(MATRIX_DEPTH_RATIO, rel=1e-12)
    lo, hi = ZONE_BOUNDS
    assert primary_angle(0.5 * lo) == 0.0 and primary_angle(0.5 * (1 + hi)) == pytest.approx(np.pi / 2)
    assert primary_angle(0.5 * (lo + hi)) == pytest.approx(np.pi / 4)
    assert np.all(np.diff(primary_angle(z)) >= 0.0)


@pytest.fixture(scope="module")
def tibia():
    mesh = cartilage_mesh("tibia", "coarse")
    return mesh, fibril_cartilage(mesh)


def test_fibre_arrangement_per_zone_on_the_tibial_cartilage(tibia):
    """Superficial primary fibrils lie in the surface, deep ones along its normal, middle ones in between; all nine
    directions are unit vectors; the secondary network holds the orthonormal frame; the fibril constants are the
    sourced ones scaled by the collagen fraction at the element's depth."""
    mesh, mat = tibia
    assert len(mat.fibres) == N_FIBRILS
    t1, t2, n = element_frames(mesh)
    np.testing.assert_allclose(np.einsum("ec,ec->e", t1, n), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(t1, t2), n, atol=1e-12)
    z = mesh.cell_depth
    zone = np.searchsorted(np.asarray(ZONE_BOUNDS), z, side="right")
    assert set(zone) == {0, 1, 2}
    for f in mat.fibres:
        np.testing.assert_allclose(np.linalg.norm(f.direction, axis=0), 1.0, atol=1e-12)
    for f in mat.fibres[:2]:                                       # primary
        cos_n = np.abs(np.einsum("ce,ec->e", f.direction, n))
        np.testing.assert_allclose(cos_n[zone == 0], 0.0, atol=1e-12)
        np.testing.assert_allclose(cos_n[zone == 2], 1.0, atol=1e-12)
        np.testing.assert_allclose(cos_n[zone == 1], np.sin(primary_angle(z[zone == 1])), atol=1e-12)
    for f, axis in zip(mat.fibres[2:5], (t1, t2, n), strict=True):  # secondary: the frame's axes
        np.testing.assert_allclose(f.direction.T, axis, atol=1e-12)
    fraction = (0.1 + 0.2 * z) * (1.4 * z * z - 1.1 * z + 0.59) / (2 * PRIMARY_RATIO + 7)
    np.testing.assert_allclose(mat.fibres[0].p1, FIBRIL_E1 * PRIMARY_RATIO * fraction, rtol=1e-12)
    np.testing.assert_allclose(mat.fibres[0].p2, FIBRIL_E2 * PRIMARY_RATIO * fraction, rtol=1e-12)
    np.testing.assert_allclose(mat.fibres[-1].p2, FIBRIL_E2 * fraction, rtol=1e-12)
    np.testing.assert_allclose(mat.E, matrix_modulus(z), rtol=1e-12)


def test_field_equals_the_point_wise_composite_of_each_element(tibia):
    """The per-element field (batched, in place) against the point-wise classes built from one element's parameters
    (one law implementation, two ways in): energy, stress and tangent at a random stretch with shear."""
    mesh, mat = tibia
    rng = np.random.default_rng(3)
    elements = rng.choice(mesh.n_cells, 6, replace=False)
    F = np.eye(3)[:, :, None] + 0.12 * rng.standard_normal((3, 3, elements.size))
    resp = mat.evaluate(F[:, :, :, None], elements=elements)
    for k, e in enumerate(elements):
        point = Composite(NeoHookean(E=float(mat.E[e]), nu=float(mat.nu)),
                          tuple(StrainStiffeningFibre(f.direction[:, e], E0=float(f.p1[e]), E_eps=float(f.p2[e]))
                                for f in mat.fibres))
        assert resp.energy[k, 0] == pytest.approx(point.energy(F[:, :, k]), rel=1e-12)
        np.testing.assert_allclose(resp.stress[:, :, k, 0], point.stress(F[:, :, k]), rtol=1e-11, atol=1e-6)
        np.testing.assert_allclose(resp.tangent[..., k, 0], point.tangent(F[:, :, k]), rtol=1e-11, atol=1e-3)


def _layered_block(layers: int = 4, h: float = 2e-3, w: float = 3e-3) -> VolumeMesh:
    """A flat cartilage layer of thickness h on a w x w patch, bone at y = 0, articular surface at y = h (normal +y,
    like a tibial plateau): prism layers as the knee meshes are made (volume_mesh.layered_wedges)."""
    tri = MeshTri1.init_tensor(np.linspace(0, w, 4), np.linspace(0, w, 4))
    sheet = np.c_[tri.p[0], np.zeros(tri.p.shape[1]), tri.p[1]]   # (x, z) grid in the plane y = 0
    faces = tri.t.T.copy()
    normal_y = np.cross(sheet[faces[:, 1]] - sheet[faces[:, 0]], sheet[faces[:, 2]] - sheet[faces[:, 0]])[:, 1]
    faces[normal_y < 0] = faces[normal_y < 0][:, [0, 2, 1]]          # CCW seen from +y (away from the bone)
    top, bottom = sheet + [0.0, h, 0.0], sheet
    nodes, wedges, nd, cd = layered_wedges(top, bottom, faces, layers, name="block")
    mesh = VolumeMesh("block", "tibia_proximal_r", nodes, wedges, nd, cd,
                      node_vectors={"normal": np.tile([0.0, 1.0, 0.0], (len(nodes), 1))})
    mesh.validate()
    assert mesh.quality().n_inverted == 0
    return mesh


def _confined_nominal_stress(stretch: float, E: float, nu: float) -> float:
    """P22 of a compressible neo-Hookean at F = diag(1, s, 1): μ (s − 1/s) + λ ln s / s."""
    mu, lam = lame_parameters(E, nu)
    return mu * (stretch - 1.0 / stretch) + lam * np.log(stretch) / stretch


def test_layered_block_confined_compression_matrix_layers_in_series():
    """Confined compression through the thickness (lateral displacements 0, top moved down by 10 % of h): the
    fibrils are all slack or unstretched, so the layers act as the depth-dependent matrix in series — one nominal
    stress P through the thickness, each layer at its own stretch — against the FE reaction and the layer
    stretches."""
    mesh = _layered_block()
    mat = fibril_cartilage(mesh)
    body = SolidBody(mesh.to_skfem(), mat)
    h, delta, layers = 2e-3, 2e-4, 4
    y = mesh.nodes[:, 1]
    all_nodes = np.arange(mesh.n_nodes)
    bottom, top = np.nonzero(np.abs(y) < 1e-12)[0], np.nonzero(np.abs(y - h) < 1e-12)[0]
    dofs = np.concatenate([body.dof(all_nodes, 0), body.dof(all_nodes, 2), body.dof(bottom, 1), body.dof(top, 1)])
    vals = np.r_[np.zeros(2 * mesh.n_nodes + bottom.size), np.full(top.size, -delta)]
    res = solve_static([body], body.n_global, dirichlet_dofs=dofs, dirichlet_values=vals)
    layer_E = matrix_modulus((np.arange(layers) + 0.5) / layers)

    def stretches(P):
        return np.array([brentq(lambda s, E=E: _confined_nominal_stress(s, E, CARTILAGE.nu) - P, 0.3, 1.0,
                                xtol=1e-15) for E in layer_E])

    P = brentq(lambda P: np.sum(h / layers * (stretches(P) - 1.0)) + delta, -5e6, -1.0, xtol=1e-9)
    reaction = body.internal_force(res.u)[body.dof(top, 1)].sum()
    assert reaction == pytest.approx(P * 9e-6, rel=1e-8)            # nominal stress x reference area (3 mm x 3 mm)
    uy = body.nodal_displacements(res.u)[1]
    levels = h - np.arange(layers + 1) * h / layers                   # from the surface (depth 0) to the bone
    u_levels = np.array([uy[np.abs(y - lv) < 1e-12].mean() for lv in levels])
    np.testing.assert_allclose(-np.diff(u_levels) / (h / layers) + 1.0, stretches(P), rtol=1e-8)
    # the stiff (deep) layers deform least
    assert np.all(np.diff(stretches(P)) > 0.0)


def test_layered_block_in_plane_stretch_engages_the_fibrils():
    """F = diag(s, 1, 1) prescribed at every node (s = 1.06 along x = -t1, the primary fibrils' in-plane direction):
    the reaction on the face x = w is Σ over layers of (h/L) w (matrix P11 + Σ_f s a_x² P_f(λ_f) / λ_f), with
    λ_f² = s² a_x² + a_y² + a_z² and P_f = E0 ε + E_ε ε² for ε = λ_f − 1 > 0 (the fibril law's closed form)."""
    mesh = _layered_block()
    mat = fibril_cartilage(mesh)
    body = SolidBody(mesh.to_skfem(), mat)
    s, w, h, layers = 1.06, 3e-3, 2e-3, 4
    u = np.zeros(body.n_global)
    u[body.dof(np.arange(mesh.n_nodes), 0)] = (s - 1.0) * mesh.nodes[:, 0]
    face = np.nonzero(np.abs(mesh.nodes[:, 0] - w) < 1e-12)[0]
    reaction = body.internal_force(u)[body.dof(face, 0)].sum()
    expected = 0.0
    first = np.arange(0, mesh.n_cells, mesh.n_cells // layers)     # one element of each layer (the layer is uniform)
    for e in first:
        mu, lam = lame_parameters(mat.E[e], mat.nu)
        P11 = mu * (s - 1.0 / s) + lam * np.log(s) / s
        for f in mat.fibres:
            a = f.direction[:, e]
            lf = np.sqrt(s * s * a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
            eps = max(lf - 1.0, 0.0)
            P11 += s * a[0] ** 2 * (f.p1[e] * eps + f.p2[e] * eps ** 2) / lf
        expected += h / layers * w * P11
    assert reaction == pytest.approx(expected, rel=1e-9)
    # the fibrils carry a real share: the matrix alone would be at least 10 % short
    matrix_only = sum(h / layers * w * (lambda m, l_: m * (s - 1 / s) + l_ * np.log(s) / s)(
        *lame_parameters(mat.E[e], mat.nu)) for e in first)
    assert reaction > 1.1 * matrix_only


def test_small_mesh_knee_solve_at_fe_fibril(tmp_path):
    """A whole knee solve at fe-fibril on a small mesh (3 mm, 3 layers: one element per zone), the loaded case of
    tests/knee_cases.py with prescribed rotations: registered as the fidelity, meets the ef criteria, the tibial
    load within 20 % of the ef knee's (its equilibrium with the same muscles and loads fixes it up to the ligaments'
    share); the .vtu export carries the material (matrix modulus, fibre directions and stretches) and the
    cartilage's fibrils are stretched somewhere (the network carries load)."""
    import meshio

    from kneefmu.knee.continuum.subsystem import FibrilContinuumKnee
    from kneefmu.knee.continuum.tissue_outputs import write_tissue_vtu
    from kneefmu.knee.fidelities import FIDELITY_CLASSES
    from kneefmu.knee.interface import KneeLoadSet, SolveOptions
    from kneefmu.knee.rigid_ef.subsystem import ElasticFoundationKnee

    module, cls = FIDELITY_CLASSES["fe-fibril"].split(":")
    assert (module, cls) == (FibrilContinuumKnee.__module__, FibrilContinuumKnee.__name__)
    knee = FibrilContinuumKnee(resolution=Resolution(3.0e-3, 3))
    assert knee.fidelity == "fe-fibril" and knee.description == ElasticFoundationKnee().description
    loads = KneeLoadSet(dict(FORCES), EXTERNAL)
    options = SolveOptions(free_rotations=False)
    ef = ElasticFoundationKnee().solve(dict(POSE), loads, options)
    out = knee.solve(dict(POSE), loads, options)
    print(f"\nsmall fe-fibril knee: {out.iterations} its, {out.solve_time:.1f} s; tibial load "
          f"{out.tibial['tib'][0]:.1f} N (ef {ef.tibial['tib'][0]:.1f} N)")
    tol_force, tol_moment = knee.tolerances(options)                   # the continuum's: 0.1 N, 0.01 N·m
    assert out.residual_force < tol_force and out.residual_moment < tol_moment
    assert out.tibial["tib"][0] == pytest.approx(ef.tibial["tib"][0], rel=0.2)
    write_tissue_vtu(knee.tissue, tmp_path)
    part = next(p for p in knee.tissue.parts if p.name == "tibia")
    cells = {k: v[0] for k, v in meshio.read(tmp_path / "knee_tibia.vtu").cell_data.items()}
    np.testing.assert_allclose(cells["matrix_modulus"], part.material.E)
    np.testing.assert_allclose(cells["fibre_0"], part.material.fibres[0].direction.T)
    stretch = np.array([cells[f"fibre_{k}_stretch"] for k in range(N_FIBRILS)])
    assert stretch.shape == (N_FIBRILS, part.mesh.n_cells) and stretch.max() > 1.01
    print(f"largest mean fibril stretch in the tibial cartilage {stretch.max():.4f}")
