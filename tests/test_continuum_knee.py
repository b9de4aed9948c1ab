"""The continuum knee fidelity behind the knee interface (kneefmu.knee.continuum.subsystem): the same description as
the ef knee, its own state format, refused settings, and the compartment outputs of the condensed contact on a small
mesh (force sums, pressure maps on the ef triangles, Newton's third law over all bodies)."""

from __future__ import annotations

import numpy as np
import pytest

from knee_cases import EXTERNAL, FORCES, POSE
from kneefmu.errors import ConvergenceError, InputError
from kneefmu.geometry.transforms import Transform
from kneefmu.knee.continuum.subsystem import (
    MAX_MULTIPLIER_UPDATES,
    IsotropicContinuumKnee,
    decode_fe_state,
    encode_fe_state,
)
from kneefmu.knee.continuum.tissue_outputs import ZONES, write_tissue_vtu, zone_stresses
from kneefmu.knee.continuum.volume_mesh import Resolution
from kneefmu.knee.interface import KneeLoadSet, SolveOptions
from kneefmu.knee.rigid_ef.mechanics import GROUP_REF_BODY, GROUPS
from kneefmu.knee.rigid_ef.subsystem import ElasticFoundationKnee
from kneefmu.vocabulary import TF_SPLIT, TISSUE_OUTPUTS, tissue_output_name

#: a small mesh (3 mm in-plane, 2 layers): the outputs' bookkeeping, not the physics, is under test here
SMALL = Resolution(3.0e-3, 2)


@pytest.fixture(scope="module")
def knee():
    return IsotropicContinuumKnee(resolution=SMALL)


def test_description_equals_the_ef_knee(knee):
    assert knee.fidelity == "fe-isotropic"
    assert knee.description == ElasticFoundationKnee().description


def test_registered_as_the_fe_isotropic_fidelity():
    from kneefmu.knee.fidelities import FIDELITY_CLASSES
    from kneefmu.vocabulary import FIDELITIES

    assert "fe-isotropic" in FIDELITIES
    module, cls = FIDELITY_CLASSES["fe-isotropic"].split(":")
    assert (module, cls) == (IsotropicContinuumKnee.__module__, IsotropicContinuumKnee.__name__)


def test_contact_law_other_than_the_tissue_refused(knee):
    knee.configure(contact_law="osim")
    for law in ("linear", "nonlinear"):
        with pytest.raises(InputError, match="contact law") as e:
            knee.configure(contact_law=law)
        assert e.value.column == "contact_law"


def test_state_round_trip_and_refusals(knee):
    tissue = np.linspace(-1e-4, 1e-4, knee.tissue.state_size)
    rigid = b'{"format":"x","coordinates":{}}'
    blob = encode_fe_state(rigid, tissue)
    r, t = decode_fe_state(blob, knee.tissue.state_size)
    assert r == rigid and np.array_equal(t, tissue)
    with pytest.raises(InputError, match="not a continuum knee state"):
        decode_fe_state(rigid)
    with pytest.raises(InputError, match="another mesh"):
        decode_fe_state(blob, knee.tissue.state_size + 3)


def _transported(w: np.ndarray, p: np.ndarray) -> np.ndarray:
    """A wrench [moment about p, force] as [moment about the origin, force]."""
    return np.r_[w[:3] + np.cross(p, w[3:]), w[3:]]


@pytest.fixture(scope="module")
def pressed(knee):
    """The small knee's condensed contact at the default pose with the tibia (and its menisci) 0.5 mm into the
    femur: (knee, result, poses)."""
    km = knee.model
    km.set_prescribed({})
    poses = km.poses(km.default_state())
    gap = knee.tissue.rigid_gaps(poses)["tf_contact"]
    up = np.array([0.0, gap + 0.5e-3, 0.0])
    moved = {b: (Transform(X.R, X.p + up) if b in ("tibia_proximal_r", GROUP_REF_BODY["meniscus_medial"],
                                                     GROUP_REF_BODY["meniscus_lateral"]) else X)
             for b, X in poses.items()}
    return knee, km.condensed_contact.evaluate(moved, jacobian=False), moved


def test_compartments_of_a_pressed_knee(pressed):
    knee, res, moved = pressed
    km = knee.model
    # Newton's third law over all bodies: the contact wrenches (about one point) add up to zero (the penalty
    # potential is invariant under a rigid motion of everything, whatever the tissue's residual)
    total = sum(_transported(res.wrenches[g], moved[GROUP_REF_BODY[g]].p) for g in GROUPS)
    F = np.linalg.norm(res.wrenches["tibia"][3:])
    assert F > 10.0
    np.testing.assert_allclose(total, 0.0, atol=1e-6 * F)
    contact, sign = km.condensed_contact.compartments(res.pairs, moved)
    assert set(contact) == set(knee.description.pressure_maps)
    tf = contact["tf"]
    np.testing.assert_allclose(contact[TF_SPLIT[0]].force + contact[TF_SPLIT[1]].force, tf.force, atol=1e-9 * F)
    np.testing.assert_allclose(tf.force, res.pairs["tf_contact"].force, atol=1e-9 * F)
    assert tf.force[1] < 0.0                                       # the femur pushes the tibia down
    assert tf.area == pytest.approx(contact[TF_SPLIT[0]].area + contact[TF_SPLIT[1]].area)
    for key, c in contact.items():
        assert c.pressure.shape == (knee.description.pressure_maps[key],)
        assert c.pressure.max() <= c.peak_pressure * (1 + 1e-12) and c.pressure.min() >= 0.0
    assert sign["tf"] == 1.0 and sign["mt_med"] == -1.0 and "pf" not in sign


def test_zone_stresses_and_vtu_of_a_pressed_knee(pressed, tmp_path):
    import meshio

    knee, res, _ = pressed
    res_u = knee.tissue.u
    zs = zone_stresses(knee.tissue, res_u)
    tib = [zs[("tibia", side, z)] for side in ("medial", "lateral") for z in ZONES if ("tibia", side, z) in zs]
    assert len(tib) >= 4 and all(np.isfinite([t.max_principal_stress, t.min_principal_stress]).all() for t in tib)
    # the pressed tibial cartilage is compressed: its most compressive principal stress is negative somewhere, of
    # the order of the contact pressure
    peak = res.pairs["tf_contact"].peak_pressure
    assert min(t.min_principal_stress for t in tib) < -0.2 * peak
    assert sum(zs[k].elements for k in zs if k[0] == "tibia") == knee.tissue.parts[
        [p.name for p in knee.tissue.parts].index("tibia")].mesh.n_cells
    paths = write_tissue_vtu(knee.tissue, tmp_path, u=res_u)
    assert {p.name for p in paths} == {"knee_femur.vtu", "knee_tibia.vtu", "knee_patella.vtu"}
    m = meshio.read(tmp_path / "knee_tibia.vtu")
    part = knee.tissue.parts[[p.name for p in knee.tissue.parts].index("tibia")]
    np.testing.assert_allclose(m.points, part.mesh.nodes)
    assert m.cell_data["cauchy_stress"][0].shape == (part.mesh.n_cells, 9)
    assert np.abs(m.point_data["displacement"]).max() > 1e-5  # the pressed tissue has moved (> 10 µm)


def test_small_mesh_knee_solve_converges_and_balances_like_the_ef_knee(knee, tmp_path):
    """A whole knee solve at fe-isotropic on the small mesh: the loaded case of tests/knee_cases.py (prescribed
    rotations), from the ef predictor. It meets the ef criteria; the total tibial contact load, which the tibia's
    equilibrium with the same muscle forces and external loads fixes up to the ligaments' share, is within 20 % of
    the ef knee's; a restart from its own state needs no iteration; the opt-in augmented-Lagrangian loop refuses a
    penetration above its tolerance when it may not update, naming it."""
    loads = KneeLoadSet(dict(FORCES), EXTERNAL)
    options = SolveOptions(free_rotations=False, force_tolerance=1e-3, moment_tolerance=1e-4)   # the ef's
    ef = ElasticFoundationKnee().solve(dict(POSE), loads, options)
    knee.tissue.reset_state()
    out = knee.solve(dict(POSE), loads, options)
    penetration = knee.tissue.max_penetration()
    print(f"\nsmall fe knee: {out.iterations} its, {out.solve_time:.1f} s; tibial load {out.tibial['tib'][0]:.1f} N "
          f"(ef {ef.tibial['tib'][0]:.1f} N); penetration {penetration * 1e3:.4f} mm")
    assert out.residual_force < options.force_tolerance and out.residual_moment < options.moment_tolerance
    assert out.tibial["tib"][0] == pytest.approx(ef.tibial["tib"][0], rel=0.2)
    assert 0.0 < penetration < 2e-3
    # the tissue outputs: the zone stresses of the solution under their vocabulary names
    zs = zone_stresses(knee.tissue)
    assert set(out.tissue) <= set(TISSUE_OUTPUTS) and len(out.tissue) == 3 * len(zs)
    k = ("tibia", "medial", "deep")
    assert out.tissue[tissue_output_name(*k, "sigma_min")] == zs[k].min_principal_stress < 0.0
    assert out.tissue[tissue_output_name(*k, "strain_max")] == zs[k].max_principal_strain
    # the deformed tissue of this solve as .vtu (the knee FMU's vtk_directory)
    paths = knee.export_tissue(tmp_path, stem="knee_t1")
    assert sorted(p.name for p in paths) == ["knee_t1_femur.vtu", "knee_t1_patella.vtu", "knee_t1_tibia.vtu"]
    assert all(p.stat().st_size > 0 for p in paths)
    state = knee.tissue.get_state()
    knee.penetration_tolerance, knee.max_multiplier_updates = 0.5 * penetration, 0
    try:
        with pytest.raises(ConvergenceError, match="still penetrates") as e:
            knee._augmented_lagrangian(dict(POSE), loads, options, out)
        assert e.value.residual == pytest.approx(penetration)
    finally:
        knee.penetration_tolerance, knee.max_multiplier_updates = None, MAX_MULTIPLIER_UPDATES
    np.testing.assert_array_equal(knee.tissue.get_state(), state)
    again = knee.solve(dict(POSE), loads, SolveOptions(free_rotations=False, start=out.state))
    assert again.iterations == 0
    np.testing.assert_allclose(again.tibial["tib"][1], out.tibial["tib"][1], atol=1e-2)


@pytest.mark.slow
def test_small_mesh_knee_solve_with_free_rotations():
    """Free secondary rotations at fe-isotropic (a measured-COP reference case of the knee FMU, small mesh): the
    rotations are unknowns of the outer Newton (free_rotation_method "newton"); where it stalls near the solution
    the search over prescribed-rotation solves finishes from its last iterate. Either way the knee_add / knee_rot
    moments end below the search's 0.25 N·m, the force residuals below the ef criteria, and the rotations within 1 deg
    of the ef knee's own (same loads, elastic-foundation contact). Takes ~2 min."""
    import json
    from pathlib import Path

    from kneefmu.knee.external_loads import LegLoadInputs

    c = json.loads((Path(__file__).parent / "fixtures" / "knee_fmu_reference.json").read_text())["cases"][2]
    loads = LegLoadInputs(np.array(c["grf"]), cop=np.array(c["cop"]), free_torque=c["free_torque"],
                          inertial_force=np.array(c["leg_inertia"][:3]),
                          inertial_moment=np.array(c["leg_inertia"][3:]))
    knee = IsotropicContinuumKnee(resolution=SMALL)
    assert knee.free_rotation_method == "newton"
    options = SolveOptions(free_rotations=True)        # the continuum fidelity's tolerances
    out = knee.solve(dict(c["pose"]), KneeLoadSet(dict(c["forces"]), loads), options)
    tol_force, tol_moment = knee.tolerances(options)
    ef = ElasticFoundationKnee().solve(dict(c["pose"]), KneeLoadSet(dict(c["forces"]), loads), options)
    print(f"\nfe free rotations {np.degrees(out.rotations)} deg ({out.solve_time:.0f} s), "
          f"ef {np.degrees(ef.rotations)}")
    assert np.abs(out.unbalanced_moments[1:]).max() < 0.25
    assert out.residual_force < tol_force and out.residual_moment < tol_moment
    np.testing.assert_allclose(out.rotations, ef.rotations, atol=np.radians(1.0))
