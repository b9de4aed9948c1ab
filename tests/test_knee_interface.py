"""The fidelity-neutral knee interface (kneefmu.knee.interface) on the ef knee: the outputs are the rigid-body
solution's, the state round-trips exactly and restarts a solve bit for bit, the declared names match the MS side of
the insertion interface, pressure maps encode exactly, bad options and fidelities are refused with their names."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from knee_cases import EXTERNAL, FORCES, POSE
from kneefmu.errors import InputError
from kneefmu.knee.fidelities import FIDELITY_CLASSES, create_knee
from kneefmu.knee.interface import (
    KneeLoadSet,
    KneeSubsystem,
    SolveOptions,
    decode_pressure_map,
    encode_pressure_map,
    pressure_map_compartment,
    pressure_map_variable,
)
from kneefmu.knee.rigid_ef.subsystem import decode_state
from kneefmu.ms.muscle_set import MuscleSet
from kneefmu.vocabulary import COMPARTMENTS, FIDELITIES


@pytest.fixture(scope="module")
def knee():
    return create_knee("ef")


def test_registry_and_description(knee):
    assert isinstance(knee, KneeSubsystem) and knee.fidelity == "ef"
    assert tuple(FIDELITY_CLASSES) == FIDELITIES
    with pytest.raises(InputError, match="fidelity 'fe'.*allowed: ef"):
        create_knee("fe")
    d = knee.description
    assert len(d.muscles) == 13 and len(d.ligament_bundles) == 91 and len(d.coordinates) == 21
    # the insertion interface: the knee's outputs are the MS subsystem's inputs, point for point
    ms = MuscleSet()
    assert d.insertions == tuple((m, p) for _, _, m, p in ms.insertion_points())
    assert set(d.pressure_maps) == set(COMPARTMENTS)
    assert d.pressure_maps["tf_medial"] == d.pressure_maps["tf"] > 1000


def test_solve_reports_the_rigid_body_solution(knee):
    loads = KneeLoadSet(FORCES, EXTERNAL)
    out = knee.solve(POSE, loads, SolveOptions(free_rotations=False))
    ref = knee.solve_prescribed(POSE, FORCES, EXTERNAL).solution
    np.testing.assert_allclose(out.unbalanced_moments, ref.unbalanced_moments, atol=1e-8)
    assert out.rotations == (0.0, 0.0)
    ins = [ref.deformed_insertions[(mi, k)] for mi, k, _, _ in knee.model.insertion_points()]
    np.testing.assert_allclose(out.insertions, np.array(ins), atol=1e-10)
    assert out.contact["tf_medial"].magnitude == pytest.approx(ref.contact["tf_medial"].magnitude, rel=1e-8)
    assert sum(out.ligament_bundles.values()) == pytest.approx(sum(ref.ligament_bundle_forces.values()), rel=1e-8)
    assert out.residual_force < 1e-3 and out.residual_moment < 1e-4
    assert out.tissue == {}  # tissue stresses are the continuum fidelities'
    # the state is the converged coordinates, exactly
    coords = decode_state(out.state)
    assert coords == {k: float(v) for k, v in out.coordinates.items()}


def test_restart_from_state_repeats_the_solve(knee):
    """Two solves from one state (``from_latest`` False) agree bit for bit: the knee forgets its solver hints (the
    wrap-geodesic warm starts) before such a solve."""
    loads = KneeLoadSet(FORCES, EXTERNAL)
    first = knee.solve(POSE, loads, SolveOptions(free_rotations=False))
    pose2 = dict(POSE, knee_flex_r=0.40)
    opts = SolveOptions(free_rotations=False, start=first.state, from_latest=False)
    a = knee.solve(pose2, loads, opts)
    b = knee.solve(pose2, loads, opts)
    assert a.state == b.state
    assert a.unbalanced_moments.tobytes() == b.unbalanced_moments.tobytes()
    assert a.insertions.tobytes() == b.insertions.tobytes()
    assert all(a.pressure_maps[k].tobytes() == b.pressure_maps[k].tobytes() for k in a.pressure_maps)


def test_free_rotations_balance_the_secondary_moments(knee):
    out = knee.solve(POSE, KneeLoadSet(FORCES, EXTERNAL), SolveOptions(free_rotations=True))
    assert np.max(np.abs(out.unbalanced_moments[1:])) < 0.25  # N·m, FREE_ROT_TOLERANCE
    assert out.rotations != (0.0, 0.0)


def test_equilibrium_tolerances_are_the_fidelitys_unless_the_options_set_them(knee):
    """SolveOptions leaves the tolerances to the fidelity: ef 1e-3 N / 1e-4 N·m, the continuum fidelities 0.1 N /
    0.01 N·m (docs/continuum.md, "Equilibrium tolerances"); a value in the options wins; a solve takes them."""
    defaults = {"ef": (1e-3, 1e-4), "fe-isotropic": (0.1, 0.01), "fe-fibril": (0.1, 0.01)}
    assert set(defaults) == set(FIDELITY_CLASSES)
    for fidelity, where in FIDELITY_CLASSES.items():
        module, name = where.split(":")
        cls = getattr(importlib.import_module(module), name)
        assert cls.tolerances(SolveOptions()) == defaults[fidelity]
        assert cls.tolerances(SolveOptions(force_tolerance=0.02)) == (0.02, defaults[fidelity][1])
        assert cls.tolerances(SolveOptions(moment_tolerance=3e-3)) == (defaults[fidelity][0], 3e-3)
    out = knee.solve(POSE, KneeLoadSet(FORCES, EXTERNAL), SolveOptions(free_rotations=False, force_tolerance=0.5))
    assert (knee.tol_force, knee.tol_moment) == (0.5, 1e-4) and out.residual_force < 0.5
    knee.solve(POSE, KneeLoadSet(FORCES, EXTERNAL), SolveOptions(free_rotations=False))
    assert (knee.tol_force, knee.tol_moment) == (1e-3, 1e-4)


def test_options_and_state_are_checked(knee):
    with pytest.raises(InputError, match="force_tolerance"):
        SolveOptions(force_tolerance=0.0)
    with pytest.raises(InputError, match=r"moment_tolerance = nan.*or None"):
        SolveOptions(moment_tolerance=float("nan"))
    with pytest.raises(InputError, match="max_iterations"):
        SolveOptions(max_iterations=0)
    with pytest.raises(InputError, match="not an ef knee state"):
        knee.solve(POSE, KneeLoadSet(FORCES, EXTERNAL), SolveOptions(start=b"{}"))
    with pytest.raises(InputError, match="contact law"):
        knee.configure(contact_law="hertz")


def test_pressure_map_encoding_is_exact():
    p = np.random.default_rng(1).random(1000) * 1e7
    p[::7] = 0.0
    assert np.array_equal(decode_pressure_map(encode_pressure_map(p), 1000), p)
    with pytest.raises(InputError, match="999 triangles"):
        decode_pressure_map(encode_pressure_map(p), 999)
    with pytest.raises(InputError, match="not an encoded pressure map"):
        decode_pressure_map("not base64!")
    for key in COMPARTMENTS:
        assert pressure_map_compartment(pressure_map_variable(key)) == key
