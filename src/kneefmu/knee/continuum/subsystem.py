"""Knee fidelities ``"fe-isotropic"`` and ``"fe-fibril"``: the rigid-body knee of :mod:`kneefmu.knee.rigid_ef` with
deformable cartilage (finite elements: neo-Hookean, or fibril-reinforced and depth-dependent,
:mod:`~kneefmu.knee.continuum.fibril_cartilage`) in place of the elastic-foundation contact (docs/continuum.md).

Everything but the contact is the ``ef`` knee's: the bodies, free coordinates, ligaments, muscles, external loads,
the Newton solver with its load steps, free secondary rotations, iteration budget, tolerances and failure rules
(:class:`~kneefmu.knee.rigid_ef.subsystem.ElasticFoundationKnee`). The contact of all six .osim pairs is
:class:`~kneefmu.knee.continuum.knee_contact.ContinuumContact`: for the body poses of each assembly the tissue
equilibrium is solved and condensed onto the rigid motions (wrench and Schur-complement tangent), through the seam
:class:`kneefmu.knee.rigid_ef.mechanics.CondensedContact`.

First version (what it is and is not):

* femoral, tibial and patellar cartilage are deformable prism-layer meshes (``resolution`` coarse ~2 mm, refined
  ~1 mm; :mod:`~kneefmu.knee.continuum.volume_mesh`), bonded to their bones; the menisci are *rigid* contact
  surfaces on the meniscus bodies (their prism meshes' superior and inferior faces; deformable menisci are next);
* material (:meth:`IsotropicContinuumKnee.cartilage_material`): the shipped model's tissue stiffness (compressible
  neo-Hookean, E = 5 MPa, ν = 0.45: the .osim's ``elastic_modulus`` / ``poissons_ratio`` of the cartilage layers, so
  the fidelities differ in model form, not in stiffness; :data:`kneefmu.knee.continuum.materials.CARTILAGE`); at
  ``fe-fibril`` a depth-dependent matrix of the same depth-average modulus with a collagen fibril network;
* outputs: every output of the ``ef`` knee, same names and meaning. Per compartment the contact force is the sum of
  the slave nodes' penalty forces (tibiofemoral split medial / lateral by the sign of the tibial node's z in the
  tibia frame, as the ``ef`` level splits its casting triangles); area = tributary area of the nodes in contact;
  the per-triangle pressure maps keep the ``ef`` triangles (the .osim casting meshes), each taking the pressure of
  the nearest slave node of the volume mesh (reference configuration, body frame);
* tissue outputs (:attr:`KneeOutputs.tissue`, :data:`kneefmu.vocabulary.TISSUE_OUTPUTS`): per cartilage part, side
  and zone the largest and most compressive principal stress and the largest principal strain
  (:func:`~kneefmu.knee.continuum.tissue_outputs.tissue_output_values`);
* state (:attr:`KneeOutputs.state`): the ``ef`` state (coordinates and free-rotation hint) and the tissue
  displacement field, as tagged JSON with base64 float64.
"""

from __future__ import annotations

import base64
import json
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from kneefmu.errors import ConvergenceError, InputError
from kneefmu.geometry.transforms import Transform
from kneefmu.knee.continuum.fibril_cartilage import fibril_cartilage
from kneefmu.knee.continuum.knee_contact import KNEE_CONTACT_QUADRATURE, ContinuumContact, knee_continuum_contact
from kneefmu.knee.continuum.materials import CARTILAGE, MaterialField, NeoHookean
from kneefmu.knee.continuum.tissue_outputs import tissue_output_values, write_tissue_vtu
from kneefmu.knee.continuum.volume_mesh import VolumeMesh
from kneefmu.knee.interface import KneeLoadSet, KneeOutputs, SolveOptions
from kneefmu.knee.rigid_ef.mechanics import BODY_GROUP, CondensedContactResult, KneeMechanics
from kneefmu.knee.rigid_ef.solver import ContactSummary
from kneefmu.knee.rigid_ef.subsystem import ElasticFoundationKnee
from kneefmu.vocabulary import PAIR_KEYS, TF_PAIR, TF_SPLIT

__all__ = ["IsotropicContinuumKnee", "FibrilContinuumKnee", "KneeContinuumContact", "encode_fe_state",
           "decode_fe_state"]

_log = logging.getLogger("kneefmu.knee.continuum")

_STATE_TAG = "kneefmu-fe-knee-state-1"
#: the continuum fidelities' equilibrium tolerances of every free body (force N, moment N·m) when the solve's options
#: leave them None: above the residual floor of the contact discretisation (docs/continuum.md, "Equilibrium
#: tolerances": a contact point whose closest master point reaches the cartilage's edge drops its force, up to
#: ~0.04 N each on the coarse knee, and the rigid-body Newton cannot resolve an equilibrium finer than such jumps)
CONTINUUM_TOLERANCES = (0.1, 0.01)
#: tissue equilibrium of every contact evaluation: 2-norm of the free nodal residual (N) and last increment (m). Not
#: loosened with the continuum's rigid-body tolerance: the condensed wrench's error can be many times the tissue's
#: residual (seen at the stair-ascent instant: one rigid pose, the tissue solved to 0.52 N and to 1e-4 N, the tibia's
#: force several N apart; docs/continuum.md, "fe-isotropic at the same instant"), so the tissue stays three orders
#: below the rigid-body force tolerance
TISSUE_FORCE_TOLERANCE = 1e-4
TISSUE_INCREMENT_TOLERANCE = 1e-7
#: augmented Lagrangian (opt-in): with a tolerance (m), a knee solve is converged only when no slave node of any pair
#: penetrates its master by more than it; Uzawa updates of the multipliers, each followed by a warm knee solve, at most
#: MAX_MULTIPLIER_UPDATES, then a ConvergenceError with the penetration. None (the default): no updates, the
#: penalty's penetration stays in the answer (docs/continuum.md, "Penalty and augmented Lagrangian": the loaded test
#: knee penetrates 1.23 mm at the default penalty; one update's tissue re-solve took > 25 iterations and minutes)
PENETRATION_TOLERANCE: float | None = None
MAX_MULTIPLIER_UPDATES = 8


class KneeContinuumContact:
    """The :class:`~kneefmu.knee.rigid_ef.mechanics.CondensedContact` of the continuum fidelities: a
    :class:`ContinuumContact` of the six .osim pairs, reported per compartment like the ``ef`` pairs."""

    def __init__(self, contact: ContinuumContact, model: KneeMechanics):
        self.contact = contact
        self._pairs = []
        for pair in model.contact_pairs:  # the .osim pairs, the ef order (the outputs' order)
            if pair.name not in contact.passes:
                raise InputError(f"continuum contact has no pair {pair.name!r}", column="pairs",
                                 allowed=", ".join(contact.passes))
            part_index, nodes = contact.reported_nodes(pair.name)
            X = contact.parts[part_index].mesh.nodes[nodes]  # the reported slave nodes, reference, body frame
            nearest = cKDTree(X).query(pair.casting.mesh.centroids)[1]  # casting triangle -> nearest slave node
            self._pairs.append((pair, X, np.asarray(nearest, dtype=np.int64)))

    def evaluate(self, poses: dict[str, Transform], *, jacobian: bool = True,
                 tolerance: float | None = None) -> CondensedContactResult:
        r = self.contact.evaluate(poses, jacobian=jacobian, force_tol=tolerance)
        return CondensedContactResult(wrenches=r.wrench, jacobian=r.jacobian, pairs=r.pairs)

    def compartments(self, pairs: Mapping, poses: dict[str, Transform]) -> tuple[dict, dict[str, float]]:
        contact: dict[str, ContactSummary] = {}
        tibia_sign: dict[str, float] = {}
        for pair, X, nearest in self._pairs:
            rep = pairs[pair.name]
            keys = [PAIR_KEYS.get(pair.name, pair.name)]
            masks = [np.ones(len(X), dtype=bool)]
            if pair.name == TF_PAIR:
                keys += list(TF_SPLIT)
                masks += [X[:, 2] < 0.0, X[:, 2] >= 0.0]
            for key, m in zip(keys, masks, strict=True):
                contact[key] = _summary(pair.name, rep, m, nearest)
            sign = (1.0 if BODY_GROUP[pair.casting.body] == "tibia" else
                    -1.0 if BODY_GROUP[pair.target.body] == "tibia" else 0.0)
            if sign:
                tibia_sign.update(dict.fromkeys(keys, sign))
        return contact, tibia_sign


def _summary(pair_name: str, rep, mask: np.ndarray, nearest: np.ndarray) -> ContactSummary:
    """One compartment of a pair report: the slave nodes in ``mask``."""
    p = np.where(mask, rep.pressure, 0.0)
    f = np.where(mask[:, None], rep.nodal_force, 0.0)
    F = f.sum(axis=0)
    a = np.where(mask & (rep.pressure > 0.0), rep.nodal_area, 0.0)
    area = float(a.sum())
    pa = p * rep.nodal_area
    cop = (pa[:, None] * rep.contact_points).sum(axis=0) / pa.sum() if pa.sum() > 0 else np.full(3, np.nan)
    return ContactSummary(F, float(np.linalg.norm(F)), area, float(p.max()) if p.size else 0.0,
                          float(pa.sum() / area) if area > 0 else 0.0, cop, p[nearest], pair_name)


def encode_fe_state(rigid_state: bytes, tissue_state: np.ndarray) -> bytes:
    """The continuum knee's restorable state: the ``ef`` state bytes and the tissue state (displacements and the
    poses they belong to, :meth:`ContinuumContact.get_state`), tagged JSON."""
    d = {"format": _STATE_TAG, "rigid": base64.b64encode(bytes(rigid_state)).decode("ascii"),
         "tissue": base64.b64encode(np.ascontiguousarray(tissue_state, dtype="<f8").tobytes()).decode("ascii")}
    return json.dumps(d, separators=(",", ":")).encode("utf-8")


def decode_fe_state(blob: bytes, size: int | None = None) -> tuple[bytes, np.ndarray]:
    """Inverse of :func:`encode_fe_state`; ``size`` checks the tissue state's length. InputError for bytes that are
    not a continuum knee state."""
    try:
        d = json.loads(bytes(blob).decode("utf-8"))
        if not isinstance(d, dict) or d.get("format") != _STATE_TAG:
            raise ValueError("no continuum knee state tag")
        rigid = base64.b64decode(d["rigid"].encode("ascii"), validate=True)
        tissue = np.frombuffer(base64.b64decode(d["tissue"].encode("ascii"), validate=True), dtype="<f8").copy()
    except (UnicodeDecodeError, ValueError, KeyError, AttributeError, TypeError) as exc:
        raise InputError(f"not a continuum knee state: {exc}", allowed=_STATE_TAG) from exc
    if size is not None and tissue.size != size:
        raise InputError(f"continuum knee state with {tissue.size} tissue values (another mesh?)",
                         allowed=f"{size} values")
    return rigid, tissue


class IsotropicContinuumKnee(ElasticFoundationKnee):
    """The ``fe-isotropic`` knee (module docstring). ``resolution``: the volume meshes' ("coarse" or "refined")."""

    fidelity = "fe-isotropic"
    default_tolerances = CONTINUUM_TOLERANCES
    #: the continuum contact's outer Newton from a nearby solution takes 6–12 steps (loaded test case: 12 from the
    #: ef solution, 6 after +1 deg flexion); the ef limit of 8 sent such solves into a continuation of many more
    #: (each contact evaluation is a tissue solve): seen in the first stance-phase run
    warm_direct_max_iter = 25
    #: free secondary rotations: unknowns of the outer Newton (one knee solve; a search over whole knee solves, the
    #: ef knee's way, costs several continuum solves); the search stays the fallback
    free_rotation_method = "newton"
    #: the augmented-Lagrangian loop's penetration tolerance (m) and its number of multiplier updates
    penetration_tolerance: float | None = PENETRATION_TOLERANCE
    max_multiplier_updates = MAX_MULTIPLIER_UPDATES

    def __init__(self, model: KneeMechanics | None = None, *, resolution: str = "coarse",
                 tol_force: float | None = None, tol_moment: float | None = None, max_iterations: int = 40,
                 penalty: float | None = None,
                 quadrature: int | None = KNEE_CONTACT_QUADRATURE):
        super().__init__(model, tol_force=tol_force, tol_moment=tol_moment, max_iterations=max_iterations)
        self.resolution = resolution
        self.tissue = knee_continuum_contact(pairs=tuple(p.name for p in self.model.contact_pairs),
                                             resolution=resolution, penalty=penalty, quadrature=quadrature,
                                             cartilage=self.cartilage_material(),
                                             force_tol=TISSUE_FORCE_TOLERANCE,
                                             increment_tol=TISSUE_INCREMENT_TOLERANCE)
        self.model.condensed_contact = KneeContinuumContact(self.tissue, self.model)

    @staticmethod
    def cartilage_material() -> NeoHookean | Callable[[VolumeMesh], MaterialField]:
        """The cartilage of this fidelity (:func:`knee_continuum_contact`'s ``cartilage``): the shipped model's
        isotropic, depth-independent tissue."""
        return CARTILAGE

    def configure(self, *, contact_law: str = "osim") -> None:
        if contact_law != "osim":
            raise InputError(f"contact law {contact_law!r}: the continuum knee's contact is the finite-element "
                             "tissue's", column="contact_law", allowed="osim")
        self.contact_law = contact_law

    def solve(self, pose: Mapping[str, float], loads: KneeLoadSet, options: SolveOptions) -> KneeOutputs:
        """:meth:`ElasticFoundationKnee.solve` with the continuum contact. Without a start (``options.start`` None
        and no latest solution to use) the rigid unknowns start from the ``ef`` knee's solution of the same
        problem (the predictor: same bodies and loads, elastic-foundation contact), the tissue from u = 0."""
        rigid = None
        if options.start is not None:
            rigid, tissue = decode_fe_state(options.start, self.tissue.state_size)
        if not options.from_latest:
            self.tissue.reset_state()
        if rigid is not None and not (options.from_latest and self._latest is not None):
            self.tissue.set_state(tissue)
        if rigid is None and not (options.from_latest and self._latest is not None):
            predicted = self._ef_predictor(pose, loads, options)
            rigid = predicted.state
            pose = dict(pose)
            if options.free_rotations:
                pose["knee_add_r"], pose["knee_rot_r"] = predicted.rotations
        out = super().solve(pose, loads, replace(options, start=rigid))
        out = self._augmented_lagrangian(pose, loads, options, out)
        return replace(out, state=encode_fe_state(out.state, self.tissue.get_state()),
                       tissue=tissue_output_values(self.tissue))

    def export_tissue(self, directory: str | Path, stem: str = "knee") -> list[Path]:
        """The deformed cartilage of the latest solve as ``<stem>_<part>.vtu``
        (:func:`~kneefmu.knee.continuum.tissue_outputs.write_tissue_vtu`: displacement, stresses, strains, zones and,
        at ``fe-fibril``, the material)."""
        return write_tissue_vtu(self.tissue, directory, stem=stem)

    def _augmented_lagrangian(self, pose: Mapping[str, float], loads: KneeLoadSet, options: SolveOptions,
                              out: KneeOutputs) -> KneeOutputs:
        """Uzawa loop on the contact multipliers (:data:`PENETRATION_TOLERANCE`; none without a tolerance): while a
        slave node penetrates more than :attr:`penetration_tolerance`, λ ← ⟨λ − ε g⟩ (the tissue re-equilibrated at
        the solved poses) and the knee is solved again from its solution.
        ``out``: the converged solve with the current multipliers; returns the last solve's outputs (with the
        updates' Newton iterations and time added) or raises ConvergenceError with the penetration."""
        if self.penetration_tolerance is None:
            return out
        iterations, solve_time = out.iterations, out.solve_time
        for update in range(self.max_multiplier_updates + 1):
            penetration = self.tissue.max_penetration()
            _log.debug("augmented Lagrangian: penetration %.4g mm after %d updates", 1e3 * penetration, update)
            if penetration <= self.penetration_tolerance:
                return replace(out, iterations=iterations, solve_time=solve_time)
            if update == self.max_multiplier_updates:
                break
            t0 = time.perf_counter()
            its = self.tissue.update_multipliers()
            _log.debug("augmented Lagrangian: update %d, tissue re-equilibrated in %d iterations, %.1f s", update + 1,
                       its, time.perf_counter() - t0)
            out = ElasticFoundationKnee.solve(self, pose, loads, replace(options, start=out.state, from_latest=False))
            iterations, solve_time = iterations + out.iterations, solve_time + out.solve_time
        raise ConvergenceError(
            f"continuum knee: a contact node still penetrates {1e3 * penetration:.4g} mm after "
            f"{self.max_multiplier_updates} multiplier updates (tolerance {1e3 * self.penetration_tolerance:.4g} mm)",
            residual=penetration, details={"penetration": penetration, "updates": self.max_multiplier_updates})

    def _ef_predictor(self, pose: Mapping[str, float], loads: KneeLoadSet, options: SolveOptions) -> KneeOutputs:
        """The same solve with the elastic-foundation contact (the ``ef`` knee on this knee's mechanics, at the
        ``ef`` tolerances unless the options set them: a close start is cheap there)."""
        contact = self.model.condensed_contact
        self.model.condensed_contact = None
        f, m = ElasticFoundationKnee.tolerances(options)
        try:
            return ElasticFoundationKnee.solve(self, pose, loads, replace(options, start=None, from_latest=False,
                                                                          force_tolerance=f, moment_tolerance=m))
        finally:
            self.model.condensed_contact = contact


class FibrilContinuumKnee(IsotropicContinuumKnee):
    """The ``fe-fibril`` knee: the ``fe-isotropic`` knee with fibril-reinforced, depth-dependent cartilage
    (:mod:`kneefmu.knee.continuum.fibril_cartilage`; the menisci rigid in both continuum fidelities until they
    deform). Same bodies, solver, state format and outputs."""

    fidelity = "fe-fibril"

    @staticmethod
    def cartilage_material() -> Callable[[VolumeMesh], MaterialField]:
        """Per cartilage mesh: its fibril-reinforced field (:func:`fibril_cartilage`)."""
        return fibril_cartilage
