"""Build the stance-phase input files kneefmu ships under models/gait/ (deterministic; rerun = same bytes).

Usage:  python scripts/build_gait_inputs.py [--shared PATH_TO_shared/data]

1. models/gait/level_walking_stance.csv — right stance of trial overground_17 (heel strike 1.2630 s, toe off
   1.9415 s), 101 points, rebuilt from overground_17_ik.mot (angles, knee and pelvis translations, 6 Hz low-pass)
   and overground_17_grf.mot (plate 2 = calcn_r per overground_17_ext_loads.xml: force, COP, free moment; 10 ms
   moving average); net joint moments and the leg inertial loads from kneefmu.inverse_dynamics on
   models/smith2019/smith2019.osim (body mass = its total mass, 62.2 kg).
2. models/gait/stair_ascent_stance.csv — an APPROXIMATION: the level-walking curves, normalised per kg
   (moments) and per body weight (GRF), passed through the sourced stair-ascent keypoints listed in
   STAIR_KEYPOINTS below (kneefmu.stance_inputs.reconstruct_curve), then scaled to 61.9 kg. Every column
   without a keypoint is the level-walking template, except knee ab/adduction and rotation: the knee model's
   loaded equilibrium under those loads (loaded_rotations; --passive-rotations keeps its unloaded passive path).
   The file's metadata says which is which.
3. models/gait/LICENSE-opensim-jam.txt (copied) and models/gait/NOTICE-gait.md.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from kneefmu.osim import load_osim  # noqa: E402
from kneefmu.stance_inputs import (ANGLES, GRF, MOMENTS, PELVIS, DEFAULT_MASS_KG, Keypoint, Provenance,  # noqa: E402
                                   StanceInputs, from_opensim, normalise, reconstruct_curve, save_stance_csv,
                                   scale_to_mass)

OUT = ROOT / "models" / "gait"
HEEL_STRIKE, TOE_OFF = 1.2630, 1.9415
IK_CUTOFF_HZ = 6.0  # low-pass of the IK before differentiation (Winter's usual figure for walking kinematics)
OPENSIM_FILES = ("overground_17_ik.mot", "walking_inverse_dynamics.sto", "overground_17_grf.mot",
                 "overground_17_ext_loads.xml", "overground_17_right_stance_101pts.csv")

COSTIGAN = "Costigan PA, Deluzio KJ, Wyss UP (2002) Knee and hip kinetics during normal stair climbing. Gait Posture 16(1):31-37"
REID = "Reid SM, Lynn SK, Musselman RP, Costigan PA (2007) Knee biomechanics of alternate stair ambulation patterns. Med Sci Sports Exerc 39(11):2005-2011"
MAKANI = ("Makani A., Computational musculoskeletal finite element model studies of a knee joint during stair "
          "ascent. M.Sc.A. thesis, Polytechnique Montreal (chapter 3 article)")
LIN = ("Lin HC, Lu TW, Hsu HC (2004) doi:10.4015/s1016237204000153 - SECONDARY, UNVERIFIED (cited by public "
       "research notes; values as given in stair_ascent_keypoints.csv)")

SHORT = {MAKANI: "Makani, M.Sc.A. thesis, Polytechnique Montreal", LIN: "Lin, Lu & Hsu 2004 - secondary, unverified"}

#: The keypoints imposed on the stair-ascent curves. Values in display units: degrees, N*m/kg (moments are
#: imposed on the per-kg template and scaled by 61.9 kg afterwards).
STAIR_KEYPOINTS: list[Keypoint] = [
    Keypoint("knee_flex_r", "value", 54.0, 20.0, MAKANI,
             "knee flexion 54 deg at 20 % stance (weighted mean of published healthy-adult data)"),
    Keypoint("knee_flex_r", "value", 60.0, 0.0, LIN,
             "'knee through ~60 deg flexion (13-60 deg)' read as ~60 deg at initial contact (timing inferred)"),
    Keypoint("knee_flex_r", "min", 13.0, None, LIN,
             "stance minimum of knee flexion ~13 deg; timing not sourced: template timing"),
    Keypoint("hip_flex_r", "max", 53.0, 0.0, LIN,
             "'stair ascent stance takes the hip to ~53 deg' read as the stance maximum at initial contact "
             "(timing inferred)"),
    Keypoint("knee_flex_r_moment", "min", -0.92, 20.0, MAKANI,
             "peak knee 'flexion moment' 0.92 N*m/kg at 20 % stance read as EXTERNAL flexion = INTERNAL "
             "extensor moment, hence negative in OpenSim sign; within the reported 0.76-1.46 N*m/kg "
             "(Costigan 2002: 1.16 +/- 0.24; Reid 2007 step-over-step: 0.96)"),
]

#: Keypoints in the file that were considered and NOT imposed, with the reason.
NOT_IMPOSED: list[tuple[str, str]] = [
    (f"knee peak adduction moment 0.42 N*m/kg ({COSTIGAN})",
     "timing not reported, and the level-walking template has no internal-abductor (negative) lobe of "
     "comparable size to scale (it would be a 6x amplification of noise); template kept"),
    (f"knee peak flexion moment 1.16 N*m/kg ({COSTIGAN}) and 0.96 N*m/kg ({REID})",
     "no timing; one value per peak can be imposed - the timed weighted mean 0.92 N*m/kg at 20 % (Makani) is"),
    ("hip peak moments (Costigan 2002 'similar peak values, different profiles')", "no number"),
    ("ascent-minus-descent differences (Protopapadaki 2007)", "differences, not absolute values"),
    ("step-up (single 20.3 cm step, step-to) hip/knee maxima", "not step-over-step stair ascent"),
    ("ankle / knee moment demand as % of strength (Reeves 2009, Samuel 2011)", "not a curve value"),
    ("vertical GRF up to 1.6 BW on a steep stair (Stacoff 2005)", "ascent/descent ambiguous, steep stair"),
    ("in vivo / model joint contact forces (Kutzner 2010, Bergmann 2001/2014, Costigan 2002, D'Lima review)",
     "outputs of the knee model (validation targets), not inputs"),
    ("stance share of the cycle (65-66 %), body-segment weights", "not curve values; no cadence was found, so "
     "the stair file has no time column"),
]


def model_mass(osim: Path) -> float:
    return float(sum(b.mass for b in load_osim(osim).bodies.values()))


def build_level_walking(shared: Path) -> StanceInputs:
    src = shared / "gait" / "level_walking"
    mass = model_mass(ROOT / "models" / "smith2019" / "smith2019.osim")
    # net joint moments from our own inverse dynamics (kneefmu.inverse_dynamics) on the shipped model: the source
    # project's walking_inverse_dynamics.sto is not used, its knee columns are what is left after the knee's
    # ligaments and contact (shared/README.md)
    lw = from_opensim(src / "overground_17_ik.mot", None, src / "overground_17_grf.mot", HEEL_STRIKE, TOE_OFF,
                      body_mass_kg=round(mass, 4), ext_loads=src / "overground_17_ext_loads.xml", n_points=101,
                      grf_smoothing_s=0.010, cutoff_hz=IK_CUTOFF_HZ)
    prov = dict(lw.provenance)
    # Knee ab/adduction and rotation: the marker-based IK values, the knee's starting point. By default the knee unit
    # solves both from its own equilibrium (free secondary rotations); prescribed, they are the IK's.
    for q in ("knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r"):
        prov[q] = Provenance("measured", prov[q].detail + "; knee secondary DOF from marker-based IK (the knee unit "
                             "computes its own translations, and by default its own ab/adduction and rotation)")
    source = ("Level walking, right stance of trial overground_17 (Lenhart 2015 subject, self-selected speed), "
              "public repository clnsmith/opensim-jam (Apache-2.0), opensim-jam-release/examples/walking: "
              "overground_17_ik.mot, overground_17_grf.mot plate 2 = calcn_r (overground_17_ext_loads.xml). "
              f"Heel strike {HEEL_STRIKE:.4f} s, toe off {TOE_OFF:.4f} s (vertical force > 20 N). "
              f"Net joint moments and leg inertial loads: kneefmu.inverse_dynamics on smith2019.osim (IK "
              f"{IK_CUTOFF_HZ:g} Hz low-pass). Body mass {lw.body_mass_kg:g} kg = total mass of smith2019.osim. "
              "Built by scripts/build_gait_inputs.py.")
    notes = ("Moments: net joint moments (no muscle, ligament or contact force inside), generalized forces of the "
             "coordinates = internal moments on the distal segment, positive in the positive coordinate direction "
             "(flexion, adduction, positive rotation, dorsiflexion); Newton-Euler with the model's segment inertias.",
             "GRF: force of the ground on the right foot, ground frame x forward, y up, z right; COP in ground "
             "(m); grf_r_ty = free moment about the vertical at the COP.",
             "leg_inertial_*: d'Alembert force (at the tibia_r origin) and moment of the bodies distal to the knee, "
             "ground axes: with their weights and the GRF they reproduce the net knee moments.")
    return replace(lw, provenance=prov, source=source, notes=notes)


def passive_path(flexion: np.ndarray, step_deg: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Knee ab/adduction and rotation (rad) of the shipped knee model's passive path at the given flexion angles:
    solved on a grid every ``step_deg`` over their range (continuation from high to low flexion, each point warm
    from the previous), then fitted by a cubic in flexion."""
    from kneefmu.knee_unit import KneeUnit, passive_neutral_rotations

    unit = KneeUnit()
    lo, hi = np.degrees(flexion.min()), np.degrees(flexion.max())
    grid = np.arange(np.floor(lo / step_deg) * step_deg, hi + step_deg, step_deg)[::-1]
    x, warm, adds, rots = (0.0, 0.0), None, [], []
    for f in grid:
        add, rot, sol = passive_neutral_rotations(unit, np.radians(f), start=x, initial=warm)
        x, warm = (add, rot), sol.coordinates
        adds.append(add)
        rots.append(rot)
    # the unloaded knee is lax near neutral (several nearly balanced angles): a cubic least-squares fit over
    # flexion gives one smooth path through the solved points
    g = np.radians(grid)
    return (np.polyval(np.polyfit(g, adds, 3), flexion), np.polyval(np.polyfit(g, rots, 3), flexion))


def loaded_rotations(inputs: StanceInputs, pct_step: float = 5.0, log=print) -> tuple[np.ndarray, np.ndarray, list]:
    """Knee ab/adduction and rotation (rad, on ``inputs.pct``) at which the shipped knee balances the loads of
    ``inputs``: the coupled knee / MS iteration (FMUs built in a temporary folder) with free secondary rotations
    (kneefmu run, default free rotations: the knee unit solves both rotations for zero unbalanced moments, the MS unit's
    knee_add/knee_rot rows released) every ``pct_step`` % of stance, warm-started along the stance phase from the
    rotations of ``inputs``; a cubic spline through the instants that converged. Returns (add, rot, the converged
    pct). Raises RuntimeError when fewer than 80 % of the instants converge."""
    import tempfile

    from scipy.interpolate import CubicSpline

    from kneefmu.stance_inputs import resample
    from kneefmu_orchestrator.master import CoupledMaster, MasterOptions, ensure_fmus

    pcts = np.arange(0.0, 100.0 + 1e-9, pct_step)
    run = resample(inputs, pcts)
    with tempfile.TemporaryDirectory(prefix="kneefmu_build_") as tmp:
        fmus = ensure_fmus(tmp)
        with CoupledMaster(fmus["MusculoskeletalOptimizer"], fmus["KneeModel"], run,
                           MasterOptions(free_rotations=True)) as master:
            results = master.run(range(len(pcts)))
    ok = [r for r in results if r.converged]
    for r in results:
        if not r.converged:
            log(f"  loaded rotations: {r.pct:g} % not converged ({r.reason[:120]}); interpolated")
    if len(ok) < 0.8 * len(pcts) or not ok[0].pct == 0.0 or not ok[-1].pct == 100.0:
        raise RuntimeError(f"loaded rotations: only {len(ok)}/{len(pcts)} instants converged "
                           f"({[r.pct for r in results if not r.converged]} failed)")
    p = np.array([r.pct for r in ok])
    add = CubicSpline(p, [r.knee_outputs["q_knee_add_r_eq"] for r in ok])(inputs.pct)
    rot = CubicSpline(p, [r.knee_outputs["q_knee_rot_r_eq"] for r in ok])(inputs.pct)
    return add, rot, list(p)


def build_stair_ascent(level: StanceInputs, mass_kg: float = DEFAULT_MASS_KG, *,
                       loaded: bool = True) -> StanceInputs:
    tpl = normalise(replace(level, cop=None, knee_translations=None, free_moment=None, time=None))
    pct = tpl.pct
    angles = np.empty_like(tpl.angles)
    moments = np.empty_like(tpl.moments)
    grf = np.empty_like(tpl.grf)
    prov: dict[str, Provenance] = {}
    used: list[Keypoint] = []
    for names, arr, mode in ((ANGLES, angles, "offset"), (MOMENTS, moments, "scale"), (GRF, grf, "scale")):
        for j, q in enumerate(names):
            kps = [k for k in STAIR_KEYPOINTS if k.column == q]
            template = tpl.display(q)
            if not kps:
                arr[:, j] = np.radians(template) if q in ANGLES else template
                what = "per-kg" if q in MOMENTS else ("per-BW" if q in GRF else "angle")
                prov[q] = Provenance("template", "template (level walking overground_17, not time-warped: no "
                                     f"sourced stair-ascent value); {what} curve"
                                     + (f" scaled to {mass_kg:g} kg" if q not in ANGLES else ""))
                continue
            curve, resolved, info = reconstruct_curve(pct, template, kps, mode=mode)
            if info["rejected"]:
                raise RuntimeError(f"{q}: keypoints rejected: {info['rejected']}")
            arr[:, j] = np.radians(curve) if q in ANGLES else curve
            how = ("time-warped " if info["anchors"] else "") + (
                f"scaled x{info['scale']:.4g} " if info["scale"] != 1.0 else "")
            def shown(k: Keypoint) -> str:
                if q in MOMENTS:
                    return f"{k.kind} {k.value:g} N*m/kg (= {k.value * mass_kg:.4g} N*m) at {k.pct:g} %"
                return f"{k.kind} {k.value:g} {'deg' if q in ANGLES else 'BW'} at {k.pct:g} %"
            cites = "; ".join(sorted({SHORT[k.citation] for k in resolved}))
            prov[q] = Provenance("sourced keypoint", "passes through " + ", ".join(shown(k) for k in resolved)
                                 + f" ({cites}); elsewhere the level-walking template {how}plus a C1 Hermite "
                                 "correction through the keypoints")
            used.extend(resolved)
    for q in PELVIS:
        prov[q] = Provenance("template", "template (level walking overground_17, not time-warped: no sourced "
                             "stair-ascent value); angle curve")
    # No source gives stair-ascent knee ab/adduction or rotation, and the walking curves belong to another
    # flexion range: the knee model's own passive path at the stair knee flexion is the start (see
    # kneefmu.knee_unit.passive_neutral_rotations); with ``loaded`` the rotations at which the knee balances the
    # reconstructed loads replace it (loaded_rotations), so that the prescribed knee is not forced out of balance.
    add, rot = passive_path(angles[:, ANGLES.index("knee_flex_r")])
    angles[:, ANGLES.index("knee_add_r")] = add
    angles[:, ANGLES.index("knee_rot_r")] = rot
    for q in ("knee_add_r", "knee_rot_r"):
        prov[q] = Provenance("template", "knee model's passive path (smith2019, kneefmu.knee_unit."
                             "passive_neutral_rotations, unloaded knee balanced in ab/adduction and rotation) at "
                             "the reconstructed knee flexion; no sourced stair-ascent value")
    norm = StanceInputs(pct=pct, angles=angles, moments=moments, grf=grf, body_mass_kg=None, normalised=True,
                        pelvis=tpl.pelvis, provenance=prov, keypoints=tuple(used))
    out = scale_to_mass(norm, mass_kg)
    if loaded:
        add, rot, converged = loaded_rotations(out)
        out.angles[:, ANGLES.index("knee_add_r")] = add
        out.angles[:, ANGLES.index("knee_rot_r")] = rot
        missing = [f"{q:g}" for q in np.arange(0.0, 100.1, 5.0) if q not in converged]
        prov = dict(out.provenance)
        for q in ("knee_add_r", "knee_rot_r"):
            prov[q] = Provenance("model", "loaded equilibrium of the shipped knee model under the reconstructed "
                                 "loads: the coupled knee/MS iteration with free secondary rotations (kneefmu run "
                                 "with its default free rotations, started from the model's passive path) every 5 % of stance, "
                                 "cubic spline through the converged instants"
                                 + (f" (interpolated at {', '.join(missing)} %)" if missing else "")
                                 + "; no sourced stair-ascent value")
        out = replace(out, provenance=prov)
    kps_si = tuple(replace(k, value=k.value * mass_kg) if k.column in MOMENTS else k for k in used)
    source = ("STAIR ASCENT, RECONSTRUCTED - NOT A MEASURED TRIAL. No open measured stair-ascent trial could be "
              "obtained. Curves = level-walking template (overground_17, models/gait/level_walking_stance.csv, "
              f"normalised per kg / per BW and scaled to {mass_kg:g} kg) made to pass through the published "
              "keypoints listed below (shared/data/gait/stair_ascent/stair_ascent_keypoints.csv). Columns marked "
              "'template' carry NO stair-ascent information. Built by scripts/build_gait_inputs.py.")
    notes = ["Sign reading: the sources' knee 'flexion moment' is the external flexion moment = internal "
             "extensor moment; our moments are internal net moments in OpenSim sign, so it is imposed negative.",
             "Method (kneefmu.stance_inputs.reconstruct_curve): angles = template + additive C1 Hermite "
             "correction (constant beyond the outermost keypoint); moments/forces = template (warped/scaled where "
             "a same-sign lobe exists) + correction pinned to zero at 0 and 100 % stance.",
             "The knee flexion moment of the walking template has no extensor lobe (this subject's level-walking "
             "net knee moment is flexor in stance), so the stair extensor peak is an added smooth bump.",
             "Not imposed (in the keypoint file but unusable for a curve):"]
    notes += [f"  - {what}: {why}" for what, why in NOT_IMPOSED]
    return replace(out, keypoints=kps_si, source=source, notes=tuple(notes))


NOTICE = """# NOTICE — gait input data (models/gait/)

## level_walking_stance.csv
Derived from the public repository **clnsmith/opensim-jam** (Apache License 2.0, see
`LICENSE-opensim-jam.txt` in this folder), `opensim-jam-release/examples/walking`: trial overground_17 of the
subject of Lenhart RL, Kaiser J, Smith CR, Thelen DG (2015) *Prediction and validation of load-dependent
behavior of the tibiofemoral and patellofemoral joints during movement*, Ann Biomed Eng 43:2675–2685.
Files used: `overground_17_ik.mot`, `overground_17_grf.mot`, `overground_17_ext_loads.xml`. Modification:
resampled to 101 points over right stance (1.2630–1.9415 s), IK low-pass filtered at 6 Hz, 10 ms moving average
on the force plate signals, COP from the moment-preserving average; net joint moments and leg inertial loads
computed by kneefmu's inverse dynamics on smith2019.osim. `opensim/walking_inverse_dynamics.sto` is copied as a
source file only (its knee columns are not net joint moments; not used for the inputs).
Built by `scripts/build_gait_inputs.py`.

## stair_ascent_stance.csv
A **reconstruction**, not a measurement: the level-walking curves above, made to pass through published
normative stair-ascent values of healthy adults, then scaled to 61.9 kg. Imposed values come from:
- Makani A., *Computational musculoskeletal finite element model studies of a knee joint during stair ascent*,
  M.Sc.A. thesis, Polytechnique Montréal (knee flexion 54° and external knee flexion moment 0.92 N·m/kg at
  20 % stance; 61.9 kg subject mass);
- Lin HC, Lu TW, Hsu HC (2004), doi:10.4015/s1016237204000153, as cited by secondary notes (unverified):
  hip ~53°, knee 13–60° flexion in stair-ascent stance.
Considered, consistent, not imposed: Costigan PA, Deluzio KJ, Wyss UP (2002) Gait Posture 16:31–37;
Reid SM et al. (2007) Med Sci Sports Exerc 39:2005–2011. Which column is sourced and which is template is
written in the file's own header.

The derived files are distributed under the same Apache-2.0 licence as the walking data.
"""


def build(shared: Path, loaded: bool = True) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    level = build_level_walking(shared)
    save_stance_csv(level, OUT / "level_walking_stance.csv")
    stair = build_stair_ascent(level, loaded=loaded)
    save_stance_csv(stair, OUT / "stair_ascent_stance.csv")
    shutil.copyfile(shared / "gait" / "level_walking" / "LICENSE-opensim-jam.txt", OUT / "LICENSE-opensim-jam.txt")
    (OUT / "NOTICE-gait.md").write_text(NOTICE, encoding="utf-8")
    # the sourced keypoint table, for reference (copied verbatim)
    shutil.copyfile(shared / "gait" / "stair_ascent" / "stair_ascent_keypoints.csv",
                    OUT / "stair_ascent_keypoints.csv")
    # the OpenSim source files (so users and tests can rebuild from models/) and the convenience extract,
    # kept for the regression test of the rebuild
    (OUT / "opensim").mkdir(exist_ok=True)
    for name in OPENSIM_FILES:
        shutil.copyfile(shared / "gait" / "level_walking" / name, OUT / "opensim" / name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data", help="path to shared/data")
    ap.add_argument("--passive-rotations", action="store_true",
                    help="stair ascent: keep the knee model's passive path as knee ab/adduction and rotation "
                         "(skip the loaded-equilibrium run, about 2 minutes)")
    args = ap.parse_args()
    build(args.shared, loaded=not args.passive_rotations)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
