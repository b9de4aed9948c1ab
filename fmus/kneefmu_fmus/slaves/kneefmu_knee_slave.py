"""KneeModel: the knee as an FMI 2.0 co-simulation slave, a thin layer over the fidelity-neutral knee interface
(:mod:`kneefmu.knee.interface`; the fidelity by the ``fidelity`` parameter, :mod:`kneefmu.knee.fidelities`).

Each doStep solves the quasi-static equilibrium of the knee for the current inputs, warm-started from the solver state
held in the FMU state (:attr:`kneefmu.knee.interface.KneeOutputs.state`, bytes). The variables are declared from the
knee's :class:`~kneefmu.knee.interface.KneeDescription`. Variables (SI; frames and signs
in docs/conventions.md):

* inputs  ``F_<muscle>`` (N, the 13 knee-crossing muscles; same names as the MS FMU's outputs),
  ``q_hip_flex_r q_hip_add_r q_hip_rot_r q_knee_flex_r q_knee_add_r q_knee_rot_r q_ankle_flex_r`` (rad),
  ``q_pelvis_tilt q_pelvis_list q_pelvis_rot`` (rad, default 0 = neutral pelvis),
  ``place_pelvis_tx|ty|tz``, ``place_knee_tx_r|ty_r|tz_r`` (m, the measured pose: place the leg in ground for the
  COP),
  ``GRF_x GRF_y GRF_z`` (N, ground frame), ``COP_x COP_y COP_z`` (m, ground) and ``T_free_y`` (N.m, free moment
  about the vertical) for the measured GRF point, ``leg_inertial_f*`` (N) / ``leg_inertial_m*`` (N.m) the d'Alembert
  wrench of the bodies distal to the knee (ground axes, force at the tibia_r origin; 0 = quasi-static),
  ``M_id_knee_flex_r M_id_knee_add_r M_id_knee_rot_r`` (N.m, the net knee moments a fitted GRF point reproduces);
* parameters ``grf_point`` (0 at the measured COP, 1 fitted to M_id_knee_*, default 1), ``contact_law`` (0 as the
  .osim says, 1 linear, 2 nonlinear), ``fidelity`` ("ef", "fe-isotropic" or "fe-fibril", docs/continuum.md),
  ``warm_start_from_latest`` (Newton starts from the latest converged solution of the instance, also after a state
  restore: iterating at one communication point then costs a warm solve per iteration),
  ``force_tolerance`` (N), ``moment_tolerance`` (N.m; 0, the default: the fidelity's own), ``max_iterations``,
  ``solve_iteration_budget`` (Newton iterations of one doStep's solve in all; past it Discard with the residual),
  ``pressure_maps`` (Boolean: fill the ``pressure_<compartment>`` String outputs), ``vtk_directory`` (String: the
  continuum fidelities write the deformed cartilage of each converged doStep there as .vtu; a failed write is a
  logged warning, the step stands);
* outputs ``U_knee_*`` (unbalanced moments, N.m), ``M_mus_knee_*`` (moment of the applied muscle forces, N.m),
  ``ins_<muscle>_<point>_<x|y|z>`` (deformed insertions, m, femur_r frame; same names as the MS FMU's inputs),
  ``q_knee_t*_r``, ``q_pf_*``, ``q_meniscus_*`` (secondary kinematics), contact per compartment ``<c>_F``, ``_Fx``,
  ``_Fy``, ``_Fz`` (N, femur_distal_r frame, force on the tibia/patella/meniscus side), ``_area`` (m2), ``_p_peak``,
  ``_p_mean`` (Pa), ``_cop_x|y|z`` (m, femur_distal_r) for c in tf_med tf_lat tf pf mf_med mt_med mf_lat mt_lat;
  total tibial load ``<c>_F``, ``_Fx``, ``_Fy``, ``_Fz`` (N, femur_distal_r, force on the tibia: femoral cartilage +
  meniscus of the side, ``KneeSolution.tibial``) for c in tib_med tib_lat tib;
  ``lig_<ligament>`` and ``lig_<bundle>`` (N); ``free_moment`` (N.m, what a fitted point could not reproduce),
  ``grf_point_x|y|z`` (m, calcn_r frame),
  ``cop_offset`` (m, fitted point to COP), ``M_ext_knee_*`` (N.m, the net knee moments the applied loads imply);
  ``residual_force`` (N), ``residual_moment`` (N.m), ``tibia_equilibrium_error`` (N), ``iterations``, ``solve_time``;
  ``pressure_<c>`` (String: the per-triangle pressure map in Pa of compartment c, base64 little-endian float64, in the
  triangle order of the compartment's casting mesh; :func:`kneefmu.knee.interface.decode_pressure_map`).

A solve that does not converge makes doStep return Discard with the residual and the body/DOF that failed in the log
and in ``last_error`` (state rolled back: the previous outputs and warm start are kept).
"""

from __future__ import annotations

import numpy as np

import kneefmu
from kneefmu.knee.external_loads import LegLoadInputs
from kneefmu.knee.fidelities import create_knee
from kneefmu.knee.interface import (
    DEFAULT_ITERATION_BUDGET,
    KneeLoadSet,
    KneeOutputs,
    SolveOptions,
    encode_pressure_map,
    pressure_map_variable,
)
from kneefmu.osim.model_file import load_osim
from kneefmu.resources import default_osim_path
from kneefmu.skeleton.kinematics import Skeleton
from kneefmu.vocabulary import (
    COMPARTMENTS,
    CONTACT_LAWS,
    DOFS,
    FIDELITIES,
    GRF_POINT_MODES,
    KNEE_ROT,
    PELVIS,
    PLACEMENT_COORDS,
    TIBIAL_LOADS,
    TISSUE_OUTPUT_KEYS,
    TISSUE_OUTPUTS,
    TISSUE_QUANTITIES,
)
from kneefmu_fmus.names import coordinate_unit, insertion_variable_names
from kneefmu_fmus.slave_base import KneefmuSlave, array_names

CONTACT_FIELDS = (("F", "N", "Contact force magnitude"), ("Fx", "N", "Contact force x (femur_distal_r)"),
                  ("Fy", "N", "Contact force y (femur_distal_r)"), ("Fz", "N", "Contact force z (femur_distal_r)"),
                  ("area", "m2", "Contact area"), ("p_peak", "Pa", "Peak contact pressure"),
                  ("p_mean", "Pa", "Mean contact pressure over the contact area"),
                  ("cop_x", "m", "Centre of pressure x (femur_distal_r)"),
                  ("cop_y", "m", "Centre of pressure y (femur_distal_r)"),
                  ("cop_z", "m", "Centre of pressure z (femur_distal_r)"))
TIBIAL_FIELDS = (("F", "Total tibial load magnitude"), ("Fx", "Total tibial load x (femur_distal_r)"),
                 ("Fy", "Total tibial load y (femur_distal_r)"), ("Fz", "Total tibial load z (femur_distal_r)"))


class KneeModel(KneefmuSlave):
    author = "kneefmu"
    description = ("Right knee (smith2019): rigid femur, tibia, patella and menisci; prescribed Grood-Suntay "
                   "rotations; 91 ligament bundles; elastic-foundation contact; quasi-static equilibrium")
    version = kneefmu.__version__

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.knee = create_knee(FIDELITIES[0])  # replaced in initialize() when the fidelity parameter says so
        d = self.knee.description
        defaults = d.coordinate_defaults
        self.muscles = list(d.muscles)
        # the knee rejects a prescribed angle outside its .osim coordinate range at solve time: declare that range
        # (read from the same model file), so that the FMU refuses what the knee would refuse, before solving
        ranges = {c: Skeleton(load_osim(default_osim_path())).coordinates[c].range for c in DOFS}
        self.add_real_array("F_in", array_names("F_", self.muscles), causality="input", unit="N", start=0.0,
                            min=0.0, max=2e4, description="Muscle force (tension)")
        self.add_real_array("pose", array_names("q_", DOFS), causality="input", unit="rad",
                            start=[defaults[c] for c in DOFS], min=[float(ranges[c][0]) for c in DOFS],
                            max=[float(ranges[c][1]) for c in DOFS],
                            description="Prescribed angle (OpenSim coordinate; range: the model's)")
        self.add_real_array("pelvis", array_names("q_", PELVIS), causality="input", unit="rad", start=0.0,
                            min=-np.pi / 2, max=np.pi / 2,
                            description="Pelvis orientation in ground (orients the leg for gravity and the GRF)")
        self.add_real_array("placement", array_names("place_", PLACEMENT_COORDS), causality="input", unit="m",
                            start=[defaults[c] for c in PLACEMENT_COORDS], min=-1e3, max=1e3,
                            nominal=[0.01 if c.startswith("knee_") else 1.0 for c in PLACEMENT_COORDS],
                            description="Measured pelvis / knee translation (IK): places the leg in ground for the "
                                        "COP (the knee solves its own translations)")
        self.add_real_array("grf", ["GRF_x", "GRF_y", "GRF_z"], causality="input", unit="N", start=0.0,
                            min=-1e4, max=1e4, description="Ground reaction force on the right foot, ground frame")
        self.add_real_array("cop", ["COP_x", "COP_y", "COP_z"], causality="input", unit="m", start=0.0,
                            min=-1e3, max=1e3, nominal=1.0, description="Centre of pressure of the GRF, ground frame "
                                                                       "(grf_point = 0)")
        self.add_real("T_free_y", causality="input", unit="N.m", start=0.0, min=-1e3, max=1e3,
                      description="Free moment of the GRF about the vertical at the COP (grf_point = 0)")
        self.add_real_array("f_inertia", ["leg_inertial_fx", "leg_inertial_fy", "leg_inertial_fz"], causality="input",
                            unit="N", start=0.0, min=-1e4, max=1e4,
                            description="d'Alembert force of the bodies distal to the knee, ground axes, at the "
                                        "tibia_r origin (0 = quasi-static)")
        self.add_real_array("m_inertia", ["leg_inertial_mx", "leg_inertial_my", "leg_inertial_mz"], causality="input",
                            unit="N.m", start=0.0, min=-1e3, max=1e3,
                            description="d'Alembert moment of the bodies distal to the knee about the tibia_r origin, "
                                        "ground axes (0 = quasi-static)")
        self.add_real_array("m_id", array_names("M_id_", KNEE_ROT), causality="input", unit="N.m", start=0.0,
                            min=-1e3, max=1e3, description="Net knee moment a fitted GRF point reproduces "
                                                           "(grf_point = 1)")
        self.add_integer("grf_point", causality="parameter", start=1, min=0, max=1,
                         description="GRF point of application: 0 the measured COP (inputs COP_*, T_free_y, "
                                     "place_*), 1 fitted on the sole to reproduce M_id_knee_* (default: a host that "
                                     "sets no COP is not given a COP at the ground origin)")
        self.add_integer("contact_law", causality="parameter", start=0, min=0, max=2,
                         description="Contact pressure law: 0 as in the .osim, 1 linear, 2 nonlinear")
        self.add_string("fidelity", causality="parameter", start=FIDELITIES[0],
                        description="Knee fidelity: 'ef' = rigid bodies with elastic-foundation contact, "
                                    "'fe-isotropic' = the same bodies with neo-Hookean finite-element cartilage, "
                                    "'fe-fibril' = with fibril-reinforced depth-dependent finite-element cartilage "
                                    f"(available: {', '.join(FIDELITIES)})")
        self.add_real("force_tolerance", causality="parameter", unit="N", start=0.0, min=0.0, max=10.0,
                      description="Converged when the force residual on every free body is below this; 0: the "
                                  "fidelity's own (KneeSubsystem.default_tolerances, docs/continuum.md)")
        self.add_real("moment_tolerance", causality="parameter", unit="N.m", start=0.0, min=0.0, max=1.0,
                      description="Converged when the moment residual on every free body is below this; 0: the "
                                  "fidelity's own (KneeSubsystem.default_tolerances, docs/continuum.md)")
        self.add_integer("max_iterations", causality="parameter", start=40, min=1, max=1000,
                         description="Newton iterations per load step")
        self.add_integer("solve_iteration_budget", causality="parameter", start=DEFAULT_ITERATION_BUDGET, min=1,
                         description="Newton iterations one doStep's knee solve may use in all (every load step, "
                                     "continuation step and free-rotation solve): past it the doStep is Discarded "
                                     "with the residual reached")
        self.add_boolean("free_secondary_rotations", causality="parameter", variability="tunable", start=False,
                         description="Solve knee ab/adduction and rotation for zero unbalanced moments (the "
                                     "q_knee_add_r and q_knee_rot_r inputs are then the starting values); false: "
                                     "prescribed")
        self.add_boolean("warm_start_from_latest", causality="parameter", variability="tunable", start=True,
                         description="Start Newton from the latest converged solution of this instance even after "
                                     "fmi2SetFMUstate (results agree within the solver tolerances); false: start "
                                     "from the solution held in the restored state (bitwise repeatable)")
        self.add_string("vtk_directory", causality="parameter", start="",
                        description="Continuum fidelities: write the deformed cartilage of every converged doStep "
                                    "as VTK files <directory>/knee_t<end time>_<part>.vtu (ParaView; a repeated "
                                    "step at one time overwrites them); empty: none")
        self.add_boolean("pressure_maps", causality="parameter", variability="tunable", start=False,
                         description="Output the per-triangle pressure maps of each step as the String outputs "
                                     "pressure_<compartment> (false: those outputs are empty)")
        self.add_real_array("U", array_names("U_", KNEE_ROT), causality="output", unit="N.m", start=0.0,
                            description="Unbalanced knee moment (moment needed at the prescribed rotation)")
        self.add_real_array("M_mus", array_names("M_mus_", KNEE_ROT), causality="output", unit="N.m", start=0.0,
                            description="Knee moment of the applied muscle forces")
        # deformed insertions: same naming as the MS FMU
        ins_names = [n for muscle, point in d.insertions for n in insertion_variable_names(muscle, point)]
        self.add_real_array("ins", ins_names, causality="output", unit="m", start=0.0,
                            description="Deformed insertion (femur_r frame) of a knee-crossing muscle path point")
        self._coord_names = list(d.coordinates)
        self.add_real_array("coords", [f"q_{c}" for c in self._coord_names], causality="output", start=0.0,
                            unit=[coordinate_unit(c) for c in self._coord_names],
                            nominal=[0.01 if coordinate_unit(c) == "m" else 1.0 for c in self._coord_names],
                            description=[f"Secondary kinematics: OpenSim coordinate {c}" for c in self._coord_names])
        contact = [(f"{short}_{fld}", unit, f"{desc}, compartment {short}")
                   for short in COMPARTMENTS.values() for fld, unit, desc in CONTACT_FIELDS]
        self._contact_names = [c[0] for c in contact]
        self.add_real_array("contact_out", self._contact_names, causality="output", start=0.0,
                            unit=[c[1] for c in contact], description=[c[2] for c in contact])
        tib = [(f"{c}_{fld}", f"{desc}, on the tibia from femoral cartilage and meniscus, compartment {c}")
               for c in TIBIAL_LOADS for fld, desc in TIBIAL_FIELDS]
        self.add_real_array("tibial_out", [n for n, _ in tib], causality="output", unit="N", start=0.0,
                            description=[d for _, d in tib])
        groups = list(d.ligament_groups)
        self._lig_groups = groups
        self.add_real_array("lig_group", array_names("lig_", groups), causality="output", unit="N", start=0.0,
                            nominal=100.0, description="Ligament force (sum of its bundles)")
        self.add_real_array("lig_bundle", array_names("lig_", d.ligament_bundles), causality="output", unit="N",
                            start=0.0, nominal=100.0, description="Ligament bundle force")
        self.add_real_array("rot_eq", ["q_knee_add_r_eq", "q_knee_rot_r_eq"], causality="output", unit="rad",
                            start=0.0,
                            description="Knee rotation used by the solve (solved when free_secondary_rotations)")
        self.add_real("free_moment", causality="output", unit="N.m", start=0.0,
                      description="Magnitude of the free moment added because the GRF alone cannot reproduce the "
                                  "three knee moments (fitted GRF point; 0 with the measured COP)")
        self.add_real("cop_offset", causality="output", unit="m", start=-1.0,
                      description="Distance of the fitted GRF point from the COP inputs (grf_point = 1 with a COP); "
                                  "-1 when not known")
        self.add_real_array("m_ext", array_names("M_ext_", KNEE_ROT), causality="output", unit="N.m", start=0.0,
                            description="Net knee moment implied by the applied external loads (GRF, weights, "
                                        "inertia)")
        self.add_real_array("grf_point_calcn", ["grf_point_x", "grf_point_y", "grf_point_z"], causality="output",
                            unit="m", start=0.0, description="GRF application point, calcn_r frame")
        self.add_real("residual_force", causality="output", unit="N", start=0.0, nominal=1e-3,
                      description="Largest force residual over the free bodies at the solution")
        self.add_real("residual_moment", causality="output", unit="N.m", start=0.0, nominal=1e-4,
                      description="Largest moment residual over the free bodies at the solution")
        self.add_real("tibia_equilibrium_error", causality="output", unit="N", start=0.0, nominal=1e-3,
                      description="Force imbalance of the tibia (external + muscle + ligament + contact)")
        tissue = [(name, TISSUE_QUANTITIES[q][0],
                   f"{TISSUE_QUANTITIES[q][1]} of the {z} zone of the {part} cartilage"
                   f"{'' if side == 'all' else ', ' + side + ' side'} (continuum fidelities; 0 at ef)")
                  for name, part, side, z, q in TISSUE_OUTPUT_KEYS]
        self.add_real_array("tissue_out", [n for n, _, _ in tissue], causality="output", start=0.0,
                            unit=[u for _, u, _ in tissue], nominal=[1e6 if u == "Pa" else 0.1 for _, u, _ in tissue],
                            description=[d for _, _, d in tissue])
        self.add_integer("iterations", causality="output", start=0, depends_on=[],
                         description="Newton iterations of the last solve")
        self.add_real("solve_time", causality="output", unit="s", start=0.0, depends_on=[],
                      description="Wall time of the last solve")
        self._pressure: dict[str, np.ndarray] = {}  # per-triangle pressure maps of the last step (pressure_maps)
        for key, n_faces in d.pressure_maps.items():
            self.add_string(pressure_map_variable(key), causality="output", depends_on=[],
                            getter=lambda key=key: (encode_pressure_map(self._pressure[key]) if key in self._pressure
                                                    else ""),
                            description=f"Per-triangle contact pressure (Pa) of compartment {key}, {n_faces} "
                                        "triangles of its casting mesh in the mesh file's order: base64 of "
                                        "little-endian float64 (empty unless pressure_maps)")
        self.warm: bytes | None = None  # solver state of the last step (KneeOutputs.state): part of the FMU state
        self.register_internal_state("warm", "_pressure")

    def initialize(self) -> None:
        if self.fidelity != self.knee.fidelity:
            knee = create_knee(self.fidelity)
            if knee.description != self.knee.description:
                raise ValueError(f"fidelity {self.fidelity!r} declares other variables than this FMU's")
            self.knee = knee
        self.knee.configure(contact_law=CONTACT_LAWS[self.contact_law])

    def step(self, t: float, dt: float) -> bool:
        pose = dict(zip(DOFS, self.pose)) | dict(zip(PELVIS, self.pelvis)) | dict(zip(PLACEMENT_COORDS,
                                                                                     self.placement))
        measured = self.grf_point == 0
        given_cop = measured or bool(np.any(self.cop))  # fitted: a COP given too gives the fitted point's offset
        external = LegLoadInputs(np.array(self.grf), cop=np.array(self.cop) if given_cop else None,
                                 free_torque=self.T_free_y if measured else 0.0,
                                 inertial_force=np.array(self.f_inertia), inertial_moment=np.array(self.m_inertia),
                                 knee_moments=np.array(self.m_id), grf_point=GRF_POINT_MODES[self.grf_point])
        options = SolveOptions(free_rotations=bool(self.free_secondary_rotations),
                               force_tolerance=self.force_tolerance or None,
                               moment_tolerance=self.moment_tolerance or None,
                               max_iterations=self.max_iterations, start=self.warm,
                               from_latest=bool(self.warm_start_from_latest),
                               iteration_budget=int(self.solve_iteration_budget))
        out = self.knee.solve(pose, KneeLoadSet(dict(zip(self.muscles, self.F_in)), external), options)
        self._write_outputs(out)
        if self.vtk_directory:
            try:  # the solve stands whatever happens to its export
                self.knee.export_tissue(self.vtk_directory, stem=f"knee_t{t + dt:.6f}")
            except OSError as exc:
                self.log_warning(f"VTK export to {self.vtk_directory!r} failed: {exc}")
        return True

    def _write_outputs(self, out: KneeOutputs) -> None:
        self.rot_eq[:] = out.rotations
        self.U[:] = out.unbalanced_moments
        self.M_mus[:] = out.muscle_moments
        self.ins[:] = out.insertions.reshape(-1)
        self.coords[:] = [out.coordinates[c] for c in self._coord_names]
        vals = []
        for key in COMPARTMENTS:
            c = out.contact[key]
            cop = np.nan_to_num(c.center_of_pressure, nan=0.0)
            vals += [c.magnitude, *c.force, c.area, c.peak_pressure, c.mean_pressure, *cop]
        self.contact_out[:] = vals
        self.tibial_out[:] = [v for c in TIBIAL_LOADS for v in
                              ((out.tibial[c][0], *out.tibial[c][1]) if c in out.tibial else (0.0,) * 4)]
        self.lig_group[:] = [out.ligament_groups.get(g, 0.0) for g in self._lig_groups]
        self.lig_bundle[:] = [out.ligament_bundles[n] for n in self.knee.description.ligament_bundles]
        self.free_moment = out.free_moment
        self.m_ext[:] = out.external_knee_moments
        self.cop_offset = float(np.nan_to_num(out.cop_offset, nan=-1.0))
        self.grf_point_calcn[:] = out.grf_point_calcn
        self.residual_force = out.residual_force
        self.residual_moment = out.residual_moment
        self.tibia_equilibrium_error = out.tibia_equilibrium_error
        self.tissue_out[:] = [out.tissue.get(n, 0.0) for n in TISSUE_OUTPUTS]
        self.iterations = out.iterations
        self.solve_time = out.solve_time
        self.warm = out.state
        self._pressure = ({k: np.asarray(out.pressure_maps[k], dtype=float)
                           for k in self.knee.description.pressure_maps}
                          if self.pressure_maps else {})
