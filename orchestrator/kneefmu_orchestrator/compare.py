"""Runs of the same activity and inputs side by side (two to six): e.g. the knee's own secondary rotations (the
default) vs prescribed ones (``--prescribed-rotations``, the source method), or the same stance phase at the knee
fidelities ``ef``, ``fe-isotropic`` and ``fe-fibril`` (``kneefmu fidelities``, which runs them and calls this).

``kneefmu report RUN_A.h5 --compare RUN_B.h5 [RUN_C.h5 ...]`` and ``kneefmu validate RUN_A.h5 --compare RUN_B.h5
[...]`` write, next to their usual files:

* ``compare_loads.png``      total tibial load (``tib_F``; the cartilage-only ``tf_F`` when a file has no
                             ``tib_F``, the panel title says so), its medial / lateral parts (``tib_med_F``,
                             ``tib_lat_F``, else ``tf_med_F``, ``tf_lat_F``) and the PF contact (``pf_F``);
* ``compare_muscles.png``    the muscle groups of :func:`kneefmu_orchestrator.report.quantities` (quadriceps,
                             hamstrings, gastrocnemii);
* ``compare_ligaments.png``  ligament groups: ACL, PCL, MCL (MCLs + MCLd + MCLp), LCL
                             (:data:`kneefmu.validation.references.LIGAMENT_REFERENCE_GROUPS`) and every other
                             group total ``lig_<name>`` the files hold (PT, PFL, ITB, ...);
* ``compare_contact_areas.png``, ``compare_peak_pressures.png``  contact area (mm²) and peak pressure (MPa) of the
                             medial and lateral tibiofemoral and the patellofemoral compartments (``<c>_area``,
                             ``<c>_p_peak``): with runs of several knee fidelities (``--fidelity``), the study's point;
* ``compare_tissue.png``     the continuum fidelities' cartilage tissue outputs
                             (:data:`kneefmu.vocabulary.TISSUE_OUTPUTS`): largest principal stress (MPa) and strain
                             of the superficial, middle and deep zones of the medial and lateral tibial cartilage.
                             These outputs are 0 at ``ef`` ("not computed"): an ``ef`` run (or a run whose output is 0
                             at every instant, or a file without them) is left out of these panels, the title says
                             which; without any run that has them the figure is not written;
* ``compare_rotations.png``  the knee ab/adduction and rotation used (knee outputs ``q_knee_add_r_eq``,
                             ``q_knee_rot_r_eq``, degrees) with the inputs' measured angles;
* ``compare.csv``            per quantity the peak (largest sample, :func:`validation.find_peak`) and its % stance
                             in each run (``output_x``, ``peak_x``, ``at_pct_x`` for run x = a, b, c, ...) and each
                             run vs A (``ratio_x_a`` = X / A, ``difference_x_a`` = X − A; with two runs the columns of
                             before: ``ratio_b_a``, ``difference_b_a``); angles have a maximum and a minimum row, the
                             most compressive stress (``sigma_min``) its minimum; every tissue output of
                             :data:`kneefmu.vocabulary.TISSUE_OUTPUTS` has a row (blank for the runs that do not
                             compute it, the note says why); the first rows give the labels (``run A``, ...);
* ``validation_compare.csv`` (``validate --compare`` only): the validation table
                             (:func:`validation.validation_rows`) of each run side by side (columns ``<c>_a``,
                             ``<c>_b``, ...).

Forces in BW (body mass × 9.80665 N), x = % stance. Run A is the first file, B, C, ... the ``--compare`` ones in
order; each is labelled by its rotation mode (and its knee fidelity unless ``ef``) — "knee's own rotations" (the
instant's ``strategy`` contains ``free-rotations``) or "prescribed rotations"; without a strategy the options'
``free_rotations`` (False = prescribed; None, the default, or True = the knee's own) — and the file name (with its
folders when the names alone are not unique); a run whose converged instants are not all in its main mode (a retry in
the other mode) is labelled "mixed", naming those instants, which the figures ring. Instants that failed (or were not
run) in a run are left out of that run's curves (gaps) and are listed in the figure titles and the csv notes; a peak
instant of one run that another run lacks is noted too.

Every file must be the same activity, the same instants (``pct``) and the same inputs as run A: the stored input
hash when both files have one, else the ``/inputs`` datasets and the body mass; otherwise :class:`InputError` naming
the file and what differs (``kneefmu`` exit code 2), before anything is written.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from kneefmu.errors import InputError
from kneefmu.stance.inputs import COP, GRF, MOMENTS
from kneefmu.validation.references import LIGAMENT_REFERENCE_GROUPS
from kneefmu.vocabulary import DOFS, FIDELITIES, KNEE_TRANSLATIONS, TISSUE_OUTPUT_KEYS, TISSUE_QUANTITIES, ZONES

from .figures import save_figure, use_file_backend
from .results import Results, load_results

if TYPE_CHECKING:
    from .validation import Peak

FREE = "knee's own rotations"
PRESCRIBED = "prescribed rotations"
#: the runs' letters, in order: A = the first file, B, C, ... the compared ones (at most six runs)
RUN_LETTERS = "ABCDEF"
#: attribute / option names under which a results file may store a hash of its inputs
INPUT_HASH_KEYS = ("input_hash", "inputs_hash", "input_sha256", "inputs_sha256")
#: load panels: quantity -> knee outputs in order of preference (the first is the total tibial load)
LOADS = {"total tibial load": ("tib_F", "tf_F"), "medial tibial load": ("tib_med_F", "tf_med_F"),
         "lateral tibial load": ("tib_lat_F", "tf_lat_F"), "PF contact": ("pf_F",)}
MUSCLE_GROUPS = ("quadriceps", "hamstrings", "gastrocnemii")
#: contact panels: quantity -> (knee output, unit, factor from SI): areas and peak pressures per compartment
CONTACT_AREAS = {"medial TF contact area": ("tf_med_area", "mm²", 1e6),
                 "lateral TF contact area": ("tf_lat_area", "mm²", 1e6), "PF contact area": ("pf_area", "mm²", 1e6)}
PEAK_PRESSURES = {"medial TF peak pressure": ("tf_med_p_peak", "MPa", 1e-6),
                  "lateral TF peak pressure": ("tf_lat_p_peak", "MPa", 1e-6),
                  "PF peak pressure": ("pf_p_peak", "MPa", 1e-6)}
ROTATIONS = {"knee ab/adduction": ("q_knee_add_r_eq", "knee_add_r"),
             "knee rotation": ("q_knee_rot_r_eq", "knee_rot_r")}
#: tissue outputs: the cartilage part's adjective, the quantity's short name and the (unit, factor from SI) of the
#: vocabulary's unit
TISSUE_PARTS = {"femur": "femoral", "tibia": "tibial", "patella": "patellar"}
TISSUE_NAMES = {"sigma_max": "σ1 largest principal stress", "sigma_min": "σ3 most compressive principal stress",
                "strain_max": "ε1 largest principal strain"}
TISSUE_UNITS = {"Pa": ("MPa", 1e-6), "1": ("-", 1.0)}
#: the tissue panels (compare_tissue.png): part, the quantities (a row of panels per quantity and side), the sides
TISSUE_FIGURE = ("tibia", ("sigma_max", "strain_max"), ("medial", "lateral"))
_INPUT_COLUMNS = {"angles": DOFS, "moments": MOMENTS, "grf": GRF, "cop": COP, "knee_translations": KNEE_TRANSLATIONS}
#: the runs' line styles by letter
_STYLE: dict[str, dict[str, Any]] = {
    "A": {"color": "tab:blue", "ls": "-", "marker": "o"}, "B": {"color": "tab:orange", "ls": "--", "marker": "s"},
    "C": {"color": "tab:green", "ls": ":", "marker": "^"}, "D": {"color": "tab:red", "ls": "-.", "marker": "D"},
    "E": {"color": "tab:purple", "ls": (0, (5, 1, 1, 1, 1, 1)), "marker": "v"},
    "F": {"color": "tab:brown", "ls": (0, (1, 1)), "marker": "P"}}
#: which extremes of a curve compare.csv gives: (row suffix, sign of the peak search)
_EXTREMES = {"max": (("", 1.0),), "min": (("", -1.0),), "both": (("max", 1.0), ("min", -1.0))}


def compare_columns(letters: str) -> tuple[str, ...]:
    """compare.csv's columns for the runs ``letters`` (e.g. "ABC"): per run its output, peak and % stance, per run
    after A its ratio and difference to A."""
    per_run = tuple(f"{c}_{x.lower()}" for x in letters for c in ("output", "peak", "at_pct"))
    vs_a = tuple(f"{c}_{x.lower()}_a" for x in letters[1:] for c in ("ratio", "difference"))
    return ("quantity", "unit") + per_run + vs_a + ("note",)


#: compare.csv's columns with two runs
COLUMNS = compare_columns("AB")


# --------------------------------------------------------------------------------------------------------------
# same inputs?
# --------------------------------------------------------------------------------------------------------------
def _planned_pct(res: Results) -> np.ndarray:
    return np.asarray(res.attrs.get("pct", res.pct), dtype=float).ravel()


def _input_hash(res: Results):
    for key in INPUT_HASH_KEYS:
        v = res.attrs.get(key, res.options.get(key))
        if v is not None and str(v):
            return str(v)
    return None


def _fmt_pcts(p) -> str:
    return ", ".join(f"{x:g}" for x in p) + " %"


def input_differences(a: Results, b: Results) -> list[str]:
    """What differs between the two runs' activity, instants and inputs (empty: the same)."""
    diffs = []
    act_a, act_b = (str(r.attrs.get("activity", "")).strip().replace("_", "-") for r in (a, b))
    if act_a != act_b:
        diffs.append(f"activity '{act_a}' vs '{act_b}'")
    pa, pb = _planned_pct(a), _planned_pct(b)
    if pa.shape != pb.shape or not np.allclose(pa, pb, rtol=0, atol=1e-9):
        diffs.append(f"instants (pct) {_fmt_pcts(pa)} vs {_fmt_pcts(pb)}")
    ha, hb = _input_hash(a), _input_hash(b)
    if ha is not None and hb is not None:
        if ha != hb:
            diffs.append(f"input hash {ha} vs {hb}")
        return diffs
    ma, mb = float(a.inputs.get("body_mass_kg", np.nan)), float(b.inputs.get("body_mass_kg", np.nan))
    if not (np.isclose(ma, mb, rtol=1e-9, atol=0) or (np.isnan(ma) and np.isnan(mb))):
        diffs.append(f"/inputs body_mass_kg {ma:g} vs {mb:g} kg")
    ka = {k for k in a.inputs if k != "body_mass_kg"}
    kb = {k for k in b.inputs if k != "body_mass_kg"}
    for k in sorted(ka ^ kb):
        diffs.append(f"/inputs/{k} only in {(a if k in ka else b).path.name}")
    for k in sorted(ka & kb):
        va, vb = np.asarray(a.inputs[k], dtype=float), np.asarray(b.inputs[k], dtype=float)
        if va.shape != vb.shape:
            diffs.append(f"/inputs/{k} shape {va.shape} vs {vb.shape}")
            continue
        same = np.isclose(va, vb, rtol=1e-9, atol=1e-12, equal_nan=True)
        if same.all():
            continue
        d = np.where(same, 0.0, np.abs(np.nan_to_num(va - vb, nan=np.inf)))
        where = np.unravel_index(int(np.argmax(d)), d.shape)
        text = f"/inputs/{k} differ (largest |difference| {d[where]:.4g}"
        if va.ndim >= 1 and where[0] < pa.size:
            text += f" at {pa[where[0]]:g} %"
        if va.ndim == 2:
            cols = _INPUT_COLUMNS.get(k, ())
            text += f", column {cols[where[1]] if where[1] < len(cols) else where[1]}"
        diffs.append(text + ")")
    return diffs


def check_same_inputs(a: Results, *others: Results) -> None:
    """InputError naming the first file that differs from run A and what differs, unless every run is the same
    activity, instants and inputs as A."""
    for letter, b in zip(RUN_LETTERS[1:], others):
        diffs = input_differences(a, b)
        if diffs:
            runs = "the two runs are" if len(others) == 1 else f"run {letter} ({b.path.name}) and run A are"
            raise InputError(f"{runs} not the same activity and inputs, cannot compare: " + "; ".join(diffs),
                             source=f"{a.path} vs {b.path}", column="--compare")


# --------------------------------------------------------------------------------------------------------------
# labels
# --------------------------------------------------------------------------------------------------------------
def options_mode(res: Results) -> str | None:
    """The run's main mode from its options: the resolved mode when recorded (``options["resolved"]``), else
    False -> prescribed, None (default) / True -> the knee's own; None when the file has neither."""
    resolved = res.options.get("resolved", {})
    value = resolved["free_rotations"] if "free_rotations" in resolved else res.options.get("free_rotations", "n/a")
    if value == "n/a":
        return None
    return PRESCRIBED if value is False else FREE


def instant_modes(res: Results) -> list[str | None]:
    """Mode of each written instant: its ``strategy`` (contains 'free-rotations' -> the knee's own), else the
    options'."""
    fallback = options_mode(res)
    out = []
    for r in res.instants:
        s = str(r.attrs.get("strategy", "")).strip()
        out.append((FREE if "free-rotations" in s else PRESCRIBED) if s else fallback)
    return out


@dataclass
class RunLabel:
    """How a run is labelled: main mode, the converged instants in the other mode, the file name."""

    run: str                     #: "A", "B", ... (:data:`RUN_LETTERS`)
    name: str
    mode: str | None
    other_mode_pct: list[float] = field(default_factory=list)
    other_mode: str | None = None
    fidelity: str = FIDELITIES[0]  #: the knee fidelity (options' ``fidelity``); named in the labels unless "ef"

    @property
    def mode_text(self) -> str:
        main = self.mode or "rotation mode not recorded"
        if not self.other_mode_pct:
            return main
        return f"{main}, mixed: {self.other_mode} at {_fmt_pcts(self.other_mode_pct)} (retries)"

    @property
    def fidelity_text(self) -> str:
        return "" if self.fidelity == FIDELITIES[0] else f", knee {self.fidelity}"

    @property
    def text(self) -> str:
        return f"{self.mode_text}{self.fidelity_text} — {self.name}"

    @property
    def short(self) -> str:
        """Legend label."""
        return f"{self.run}: {self.mode or 'mode not recorded'}{' (mixed)' if self.other_mode_pct else ''}" \
               f"{self.fidelity_text}, {self.name}"


def run_label(res: Results, run: str = "A", name: str | None = None) -> RunLabel:
    modes = instant_modes(res)
    ok = [m for m, r in zip(modes, res.instants) if r.status == "converged"]
    main = options_mode(res)
    if main is None:
        known = [m for m in (ok or modes) if m is not None]
        main = max((FREE, PRESCRIBED), key=known.count) if known else None
    other = [r.pct for m, r in zip(modes, res.instants)
             if r.status == "converged" and m is not None and main is not None and m != main]
    return RunLabel(run, name or res.path.name, main, other,
                    (FREE if main == PRESCRIBED else PRESCRIBED) if other else None,
                    str(res.options.get("fidelity", FIDELITIES[0])))


def _names(paths: Sequence[Path]) -> list[str]:
    """The runs' names in the labels: the file names, or with as many of their folders as make them unique."""
    depth = max(len(p.parts) for p in paths)
    for k in range(1, depth + 1):
        names = [str(Path(*p.parts[-k:])) for p in paths]
        if len(set(names)) == len(names):
            return names
    return [str(p) for p in paths]    # the same file more than once: the letters tell them apart


# --------------------------------------------------------------------------------------------------------------
# curves
# --------------------------------------------------------------------------------------------------------------
@dataclass
class Curve:
    quantity: str
    unit: str
    output: str
    values: np.ndarray
    reference: np.ndarray | None = None      #: e.g. the inputs' angle (rotations)
    extremes: str = "max"                    #: compare.csv's peak: the "max", the "min" or "both" (:data:`_EXTREMES`)


def _ok(res: Results) -> np.ndarray:
    return np.array([r.status == "converged" for r in res.instants], dtype=bool)


def _knee(res: Results, name: str) -> np.ndarray:
    return np.where(_ok(res), res.series(name, "knee"), np.nan)


def ligament_groups(res: Results) -> dict[str, tuple[str, ...]]:
    """Ligament group -> its ``lig_*`` outputs: the reference groups (MCL = MCLs + MCLd + MCLp), then every other
    group total (``lig_<letters>``, no bundle number) of the file."""
    knee = set(res.output_names("knee"))
    groups: dict[str, tuple[str, ...]] = {}
    used: set[str] = set()
    for g, parts in LIGAMENT_REFERENCE_GROUPS.items():
        present = tuple(f"lig_{p}" for p in parts if f"lig_{p}" in knee)
        used |= {f"lig_{p}" for p in parts}
        if present:
            groups[g] = present
    for n in res.output_names("knee"):
        if n not in used and re.fullmatch(r"lig_[A-Za-z]+", n):
            groups[n[4:]] = (n,)
    return groups


def run_curves(res: Results) -> dict[str, Curve]:
    """The compared curves of one run by quantity (BW / degrees; NaN at failed instants)."""
    from .report import quantities

    bw = res.body_weight
    knee = set(res.output_names("knee"))
    out: dict[str, Curve] = {}
    for q, cands in LOADS.items():
        name = next((c for c in cands if c in knee), None)
        if name is not None:
            out[q] = Curve(q, "BW", name, _knee(res, name) / bw)
    q_report = quantities(res)
    for g in MUSCLE_GROUPS:
        if g in q_report:
            out[g] = Curve(g, "BW", g, q_report[g])
    for q, (name, unit, factor) in {**CONTACT_AREAS, **PEAK_PRESSURES}.items():
        if name in knee:
            out[q] = Curve(q, unit, name, _knee(res, name) * factor)
    for g, parts in ligament_groups(res).items():
        out[f"{g} ligament"] = Curve(f"{g} ligament", "BW", " + ".join(parts),
                                     np.sum([_knee(res, p) for p in parts], axis=0) / bw)
    angles = np.asarray(res.inputs.get("angles", np.zeros((0, len(DOFS)))), dtype=float)
    in_pct = np.asarray(res.inputs.get("pct", []), dtype=float)
    for q, (name, col) in ROTATIONS.items():
        if name not in knee:
            continue
        ref = None
        if angles.ndim == 2 and angles.shape[0] == in_pct.size and in_pct.size:
            j = DOFS.index(col)
            ref = np.array([np.degrees(angles[int(np.argmin(np.abs(in_pct - p))), j])
                            if np.min(np.abs(in_pct - p)) < 1e-6 else np.nan for p in res.pct])
        out[q] = Curve(q, "deg", name, np.degrees(_knee(res, name)), ref, "both")
    return out | tissue_curves(res)


def tissue_quantity(part: str, side: str, zone: str, quantity: str) -> str:
    """The compared quantity of a tissue output, e.g. 'tibial cartilage medial deep, σ1 largest principal stress'."""
    where = f"{TISSUE_PARTS.get(part, part)} cartilage" + ("" if side == "all" else f" {side}")
    return f"{where} {zone}, {TISSUE_NAMES.get(quantity, quantity)}"


#: compared quantity -> (knee output, part, side, zone, quantity) of every tissue output
TISSUE = {tissue_quantity(*key[1:]): key for key in TISSUE_OUTPUT_KEYS}


def tissue_absence(res: Results, name: str) -> str | None:
    """Why the run has no values of tissue output ``name`` (None: it has): not computed at ``ef``, not in the file, or
    0 at every converged instant (the knee FMU's "not computed")."""
    fidelity = str(res.options.get("fidelity", FIDELITIES[0]))
    if fidelity == FIDELITIES[0]:
        return f"not computed at knee {fidelity}"
    if name not in set(res.output_names("knee")):
        return "not in the results file"
    v = _knee(res, name)
    if not np.any(np.isfinite(v) & (v != 0.0)):
        return "not computed (0 at every converged instant)"
    return None


def tissue_curves(res: Results) -> dict[str, Curve]:
    """The run's tissue outputs that it computes (:func:`tissue_absence`), in MPa and as strains; the most
    compressive stress (``sigma_min``) compared by its minimum."""
    out = {}
    for q, (name, _, _, _, quantity) in TISSUE.items():
        if tissue_absence(res, name) is None:
            unit, factor = TISSUE_UNITS.get(TISSUE_QUANTITIES[quantity][0], (TISSUE_QUANTITIES[quantity][0], 1.0))
            out[q] = Curve(q, unit, name, _knee(res, name) * factor, extremes="min" if name.endswith("_min") else "max")
    return out


# --------------------------------------------------------------------------------------------------------------
# table
# --------------------------------------------------------------------------------------------------------------
@dataclass
class ComparedRun:
    """One run of a comparison: its results, label and compared curves."""

    res: Results
    label: RunLabel
    curves: dict[str, Curve]

    @property
    def letter(self) -> str:
        return self.label.run


def _f(v, digits=3) -> str:
    return "" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _missing(res: Results) -> tuple[list[float], list[float]]:
    """(failed instants, planned instants not written) of a run, % stance."""
    failed = [r.pct for r in res.instants if r.status != "converged"]
    written = res.pct
    not_run = [p for p in _planned_pct(res) if not np.any(np.abs(written - p) < 1e-9)]
    return failed, not_run


def gap_notes(res: Results, run: str) -> list[str]:
    failed, not_run = _missing(res)
    notes = []
    if failed:
        notes.append(f"{run} failed at {_fmt_pcts(failed)} (left out)")
    if not_run:
        notes.append(f"{run} not run at {_fmt_pcts(not_run)} (left out)")
    return notes


def _all_gaps(runs: Sequence[ComparedRun]) -> list[str]:
    return [n for r in runs for n in gap_notes(r.res, r.letter)]


def _quantities(runs: Sequence[ComparedRun]) -> list[str]:
    """Every compared quantity of the runs, in order of first appearance (run A's first)."""
    return list(dict.fromkeys(q for r in runs for q in r.curves))


def _absence_note(run: ComparedRun, q: str) -> str:
    why = tissue_absence(run.res, TISSUE[q][0]) if q in TISSUE else None
    return f"{run.letter}: {why}" if why else f"not in {run.letter}'s results file"


def _left_out_notes(runs: Sequence[ComparedRun], q: str, peaks: dict[str, Peak | None]) -> list[str]:
    """'X's peak instant p % is left out in Y, Z' for every run X whose peak instant other runs lack (or fail)."""
    notes = []
    for run in runs:
        p = peaks[run.letter]
        if p is None:
            continue
        lacking = []
        for other in runs:
            oc = other.curves.get(q)
            if other is run or oc is None:
                continue
            j = np.flatnonzero(np.abs(other.res.pct - p.pct) < 1e-9)
            if j.size == 0 or not np.isfinite(oc.values[j[0]]):
                lacking.append(other.letter)
        if lacking:
            notes.append(f"{run.letter}'s peak instant {p.pct:g} % is left out in {', '.join(lacking)}")
    return notes


def compare_rows(runs: Sequence[ComparedRun]) -> list[dict]:
    """One row per quantity and extreme (keys :func:`compare_columns`): peak and % stance of each run, each run
    after A vs A (X / A, X − A), notes."""
    from .validation import find_peak

    gaps = _all_gaps(runs)
    rows = []
    for q in _quantities(runs):
        first = next(r.curves[q] for r in runs if q in r.curves)
        digits = {"deg": 2, "-": 4}.get(first.unit, 3)
        for kind, sign in _EXTREMES[first.extremes]:
            notes = []
            peaks: dict[str, Peak | None] = {}
            for run in runs:
                c = run.curves.get(q)
                peaks[run.letter] = None if c is None else find_peak(run.res.pct, sign * c.values)
                if c is None:
                    notes.append(_absence_note(run, q))
                elif peaks[run.letter] is None:
                    notes.append(f"{run.letter}: no finite value")
            notes += _left_out_notes(runs, q, peaks) + gaps
            values = {x: sign * p.value if p else np.nan for x, p in peaks.items()}
            row = {"quantity": f"{q}, {kind}" if kind else q, "unit": first.unit}
            for run in runs:
                x, c, p = run.letter.lower(), run.curves.get(q), peaks[run.letter]
                row |= {f"output_{x}": c.output if c else "", f"peak_{x}": _f(values[run.letter], digits),
                        f"at_pct_{x}": f"{p.pct:g}" if p else ""}
            va = values[runs[0].letter]
            for run in runs[1:]:
                x, vx = run.letter.lower(), values[run.letter]
                ratio = vx / va if np.isfinite(va) and np.isfinite(vx) and va != 0 else np.nan
                row |= {f"ratio_{x}_a": _f(ratio, 3), f"difference_{x}_a": _f(vx - va, digits)}
            row["note"] = "; ".join(notes)
            rows.append(row)
    return rows


def write_rows(rows: list[dict], path: Path, columns=COLUMNS, labels: Sequence[RunLabel] = (),
               label_column: str = "note", notes: Sequence[str] = ()) -> Path:
    """CSV of ``rows``; with ``labels`` a leading row per run, ``quantity`` = ``run A``, ``run B``, ..., the label
    in ``label_column``; then a row ``note`` per note (e.g. a run that failed)."""
    with Path(path).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, lineterminator="\n")
        w.writeheader()
        for lab in labels:
            w.writerow({"quantity": f"run {lab.run}", label_column: lab.text})
        for note in notes:
            w.writerow({"quantity": "note", label_column: note})
        w.writerows(rows)
    return Path(path)


def rows_text(rows: list[dict], letters: str = "AB") -> str:
    width = max([34] + [len(r["quantity"]) + len(r["unit"]) + 3 for r in rows])
    lines = [f"{'quantity':{width}s}" + "".join(f" {x + ' peak':>14s}" for x in letters)
             + "".join(f" {x + '/A':>6s}" for x in letters[1:])]
    for r in rows:
        peaks = []
        for x in letters.lower():
            peaks.append(f"{r[f'peak_{x}']} @{r[f'at_pct_{x}']}" if r[f"peak_{x}"] else "-")
        ratios = [r[f"ratio_{x}_a"] or "-" for x in letters[1:].lower()]
        lines.append(f"{r['quantity'] + ' (' + r['unit'] + ')':{width}s}" + "".join(f" {p:>14s}" for p in peaks)
                     + "".join(f" {v:>6s}" for v in ratios))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------------
# validation side by side
# --------------------------------------------------------------------------------------------------------------
VALIDATION_SHARED = ("activity", "quantity", "unit", "reference", "ref_value", "ref_low", "ref_high", "ref_pct",
                     "goal")
VALIDATION_PER_RUN = ("model_output", "model_peak", "model_pct", "ratio", "timing_offset_pct", "meets_goal", "note")


def validation_columns(letters: str) -> tuple[str, ...]:
    """validation_compare.csv's columns for the runs ``letters``: the shared ones, then each run's."""
    return VALIDATION_SHARED + tuple(f"{c}_{x.lower()}" for x in letters for c in VALIDATION_PER_RUN)


#: validation_compare.csv's columns with two runs
VALIDATION_COLUMNS = validation_columns("AB")


def validation_side_by_side(results: Sequence[Results]) -> list[dict]:
    """:func:`validation.validation_rows` of each run, matched by (quantity, reference) in order of first appearance
    (run A's first); keys :func:`validation_columns`. InputError (file named) when a run cannot be validated."""
    from kneefmu.validation.references import load_comak_reference, load_in_vivo_references

    from .validation import model_curves, validation_rows

    curves = [model_curves(r) for r in results]
    refs = load_in_vivo_references()
    comak = load_comak_reference() if curves[0].activity == "level_walking" else None
    by_run = [{(r["quantity"], r["reference"]): r for r in validation_rows(mc, comak, refs)} for mc in curves]
    out = []
    for key in dict.fromkeys(k for rows in by_run for k in rows):
        first = next(rows[key] for rows in by_run if key in rows)
        row = {c: first[c] for c in VALIDATION_SHARED}
        for x, rows in zip(RUN_LETTERS.lower(), by_run):
            src = rows.get(key)
            for c in VALIDATION_PER_RUN:
                row[f"{c}_{x}"] = src[c] if src else ""
        out.append(row)
    return out


def validation_text(rows: list[dict], labels: Sequence[RunLabel]) -> str:
    letters = "".join(lab.run for lab in labels)
    lines = ["validation side by side: " + "; ".join(f"{lab.run} = {lab.text}" for lab in labels),
             f"{'quantity':50s}" + "".join(f" {x:>16s}" for x in letters)
             + f"  {'reference':>16s}  {'meets ' + '/'.join(letters):9s} goal"]
    for r in rows:
        u = r["unit"]
        model = [f"{r[f'model_peak_{x}']} {u}" + (f" @{r[f'model_pct_{x}']}" if r[f"model_pct_{x}"] else "")
                 for x in letters.lower()]
        ref = (f"{r['ref_value']} {u}" + (f" @{r['ref_pct']}" if r["ref_pct"] else "")) if r["ref_value"] else \
            (f"{r['ref_low']}-{r['ref_high']} {u}" if r["ref_low"] else "-")
        meets = "/".join(r[f"meets_goal_{x}"] or "-" for x in letters.lower()) if r["goal"] else ""
        lines.append((f"{r['quantity']:50s}" + "".join(f" {m:>16s}" for m in model)
                      + f"  {ref:>16s}  {meets:9s} {r['goal']}").rstrip())
    goals = [r for r in rows if r["goal"]]
    lines.append("goals met: " + ", ".join(f"{x} {sum(r[f'meets_goal_{x.lower()}'] == 'yes' for r in goals)} of "
                                           f"{len(goals)}" for x in letters))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------------------------
def _panel(ax, runs: Sequence[ComparedRun], q: str, ylabel: str) -> None:
    """Every run's curve of ``q`` on ``ax`` (a run without it left out); instants in the other mode ringed."""
    for run in runs:
        c, lab = run.curves.get(q), run.label
        if c is None:
            continue
        st = _STYLE[lab.run]
        ax.plot(run.res.pct, c.values, ms=3, lw=1.3, label=lab.short, **st)
        if lab.other_mode_pct:
            k = np.array([any(abs(p - x) < 1e-9 for x in lab.other_mode_pct) for p in run.res.pct])
            ax.plot(run.res.pct[k], c.values[k], "o", ms=10, mfc="none", mec=st["color"], mew=1.2,
                    label=f"{lab.run}: {lab.other_mode} (retry)")
    ax.set(xlabel="% stance", ylabel=ylabel, xlim=(0, 100))
    ax.grid(alpha=0.3)


def _suptitle(fig, what: str, activity: str, runs: Sequence[ComparedRun], gaps: list[str]) -> None:
    text = f"{what} — {activity}\n" + "\n".join(f"{r.letter}: {r.label.text}" for r in runs)
    if gaps:
        text += "\n" + "; ".join(gaps)
    fig.suptitle(text, fontsize=9)


def _grid(n: int, ncol: int, title_lines: int, size=(4.6, 3.6)):
    import matplotlib.pyplot as plt

    nrow = max(int(np.ceil(n / ncol)), 1)
    ncol = min(ncol, max(n, 1))
    fig, axes = plt.subplots(nrow, ncol, figsize=(size[0] * ncol, size[1] * nrow + 0.2 * title_lines + 0.4),
                             squeeze=False)
    return fig, axes.ravel()


def _figure(runs: Sequence[ComparedRun], quantities: list[str], titles: dict[str, str], what: str,
            ylabel: str | dict[str, str], activity: str, gaps, out: Path, ncol: int = 2, extra=None) -> Path:
    """One panel per quantity (every run's curve); ``ylabel`` one for all panels or per quantity."""
    fig, axes = _grid(len(quantities), ncol, 2 + len(runs) + bool(gaps))
    for k, (ax, q) in enumerate(zip(axes, quantities)):
        _panel(ax, runs, q, ylabel if isinstance(ylabel, str) else ylabel[q])
        if extra is not None:
            extra(ax, q)
        ax.set_title(titles.get(q, q), fontsize=9)
        if k == 0 or extra is not None:   # one legend (the runs are the same in every panel)
            ax.legend(fontsize=6.5, framealpha=0.7)
    for ax in axes[len(quantities):]:
        ax.axis("off")
    if not quantities:
        axes[0].text(0.5, 0.5, "none of these outputs in any results file", ha="center",
                     transform=axes[0].transAxes)
    _suptitle(fig, what, activity, runs, gaps)
    return save_figure(fig, out)


def _load_titles(runs: Sequence[ComparedRun]) -> dict[str, str]:
    titles = {}
    for q, cands in LOADS.items():
        parts = []
        for run in runs:
            c = run.curves.get(q)
            if c is None:
                parts.append(f"not in {run.letter}")
            elif c.output != cands[0]:
                parts.append(f"{run.letter}: {c.output}, cartilage only ({cands[0]} not in the file)")
        used = {c.output for c in (r.curves.get(q) for r in runs) if c is not None}
        head = f"{q} ({', '.join(sorted(used)) or cands[0]})"
        titles[q] = head + ("\n" + "; ".join(parts) if parts else "")
    return titles


def _tissue_figure(runs: Sequence[ComparedRun], activity: str, gaps: list[str], out: Path) -> Path | None:
    """compare_tissue.png (:data:`TISSUE_FIGURE`): a row of zone panels per quantity and side, the runs that do not
    compute the tissue outputs left out (named in the title); None (no figure) when no run has them."""
    part, quantities, sides = TISSUE_FIGURE
    keys = {(p, s, z, qq): q for q, (_, p, s, z, qq) in TISSUE.items()}
    panels = [keys[(part, side, zone, quantity)] for quantity in quantities for side in sides
              for zone in ZONES if (part, side, zone, quantity) in keys]
    panels = [q for q in panels if any(q in r.curves for r in runs)]
    if not panels:
        return None
    left_out = {}
    for run in runs:
        if not any(q in run.curves for q in panels):
            left_out[run.letter] = tissue_absence(run.res, TISSUE[panels[0]][0]) or "no values"
    what = f"Cartilage tissue, {TISSUE_PARTS[part]} cartilage per zone (continuum fidelities)"
    if left_out:
        gaps = ["left out: " + "; ".join(f"{x} ({why})" for x, why in left_out.items()), *gaps]
    ylabels = {q: f"{TISSUE_NAMES.get(TISSUE[q][4], TISSUE[q][4]).split(' ')[0]} ({runs_unit(runs, q)})"
               for q in panels}
    titles = {q: f"{q}\n({TISSUE[q][0]})" for q in panels}
    return _figure(runs, panels, titles, what, ylabels, activity, gaps, out / "compare_tissue.png",
                   ncol=len(ZONES))


def runs_unit(runs: Sequence[ComparedRun], q: str) -> str:
    return next(r.curves[q].unit for r in runs if q in r.curves)


def _figures(runs: Sequence[ComparedRun], activity: str, gaps: list[str], out: Path) -> list[Path]:
    """The compare figures but the tissue one."""

    def present(qs) -> list[str]:
        return [q for q in qs if any(q in r.curves for r in runs)]

    files = [_figure(runs, present(LOADS), _load_titles(runs), "Knee loads", "force (BW)", activity, gaps,
                     out / "compare_loads.png")]
    files.append(_figure(runs, present(MUSCLE_GROUPS), {}, "Muscle groups", "force (BW)", activity, gaps,
                         out / "compare_muscles.png", ncol=3))
    ligs = [q for q in _quantities(runs) if q.endswith(" ligament")]
    lig_titles = {q: f"{q} ({next(r.curves[q] for r in runs if q in r.curves).output})" for q in ligs}
    files.append(_figure(runs, ligs, lig_titles, "Ligament groups", "force (BW)", activity, gaps,
                         out / "compare_ligaments.png", ncol=4))
    for group, what, unit, stem in ((CONTACT_AREAS, "Contact areas", "area (mm²)", "compare_contact_areas.png"),
                                    (PEAK_PRESSURES, "Peak contact pressures", "pressure (MPa)",
                                     "compare_peak_pressures.png")):
        files.append(_figure(runs, present(group), {q: f"{q} ({group[q][0]})" for q in group}, what, unit,
                             activity, gaps, out / stem, ncol=3))

    def inputs_line(ax, q):
        ref = next((c.reference for c in (r.curves.get(q) for r in runs) if c is not None and c.reference is not None),
                   None)
        if ref is not None:
            ax.plot(runs[0].res.pct, ref, ":", color="0.4", lw=1.2,
                    label=f"inputs ({ROTATIONS[q][1]}: the prescribed angle)")

    rot_titles = {q: f"{q} used ({ROTATIONS[q][0]})" for q in ROTATIONS}
    files.append(_figure(runs, present(ROTATIONS), rot_titles, "Knee ab/adduction and rotation used",
                         "angle (deg)", activity, gaps, out / "compare_rotations.png", extra=inputs_line))
    return files


# --------------------------------------------------------------------------------------------------------------
def load_compared(results_a: str | Path, compare: str | Path | Sequence[str | Path]) -> list[ComparedRun]:
    """Load run A and the runs compared with it (one file or several, at most :data:`RUN_LETTERS` in all), check
    that they are comparable (InputError naming the file and what differs) and label them A, B, C, ..."""
    others = [compare] if isinstance(compare, (str, Path)) else list(compare)
    if len(others) >= len(RUN_LETTERS):
        raise InputError(f"{len(others)} files to compare with {results_a}", column="--compare",
                         allowed=f"1 to {len(RUN_LETTERS) - 1} files")
    results = [load_results(p) for p in [results_a, *others]]
    check_same_inputs(results[0], *results[1:])
    names = _names([r.path for r in results])
    return [ComparedRun(r, run_label(r, x, n), run_curves(r)) for r, x, n in zip(results, RUN_LETTERS, names)]


def make_compare(results_a: str | Path, compare: str | Path | Sequence[str | Path], out_dir: str | Path, *,
                 validation: bool = False, notes: Sequence[str] = ()) -> tuple[list[Path], str]:
    """Check that the runs (``results_a`` and the file or files ``compare``; none: run A alone) are comparable
    (InputError naming the file and what differs), then write the compare figures, ``compare.csv`` and, with
    ``validation``, ``validation_compare.csv`` into ``out_dir``; return the files and the printed text. ``notes``:
    lines about the runs (e.g. a fidelity whose run failed and wrote no file), in the text and the csvs."""
    use_file_backend()
    runs = load_compared(results_a, compare)
    labels = [r.label for r in runs]
    letters = "".join(lab.run for lab in labels)
    vrows = validation_side_by_side([r.res for r in runs]) if validation else None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gaps = _all_gaps(runs)
    activity = str(runs[0].res.attrs.get("activity", ""))
    files = _figures(runs, activity, gaps, out)
    tissue = _tissue_figure(runs, activity, gaps, out)
    files += [tissue] if tissue is not None else []
    rows = compare_rows(runs)
    files.append(write_rows(rows, out / "compare.csv", compare_columns(letters), labels=labels, notes=notes))
    text = [f"compare ({activity}, {len(runs[0].res.pct)} instants): "
            + "; ".join(f"{lab.run} = {lab.text}" for lab in labels), rows_text(rows, letters)]
    modes = {lab.mode for lab in labels}
    if len(labels) > 1 and len(modes) == 1 and None not in modes:
        text.append(f"note: {'both' if len(labels) == 2 else 'all'} runs' main mode is {labels[0].mode}")
    if tissue is None:
        text.append("compare_tissue.png not written: no run has tissue outputs (knee ef, or a results file without "
                    "them)")
    text += [f"left out: {g}" for g in gaps] + [f"note: {n}" for n in notes]
    if vrows is not None:
        files.append(write_rows(vrows, out / "validation_compare.csv", validation_columns(letters), labels=labels,
                                label_column="reference", notes=notes))
        text.append(validation_text(vrows, labels))
    return files, "\n".join(text)
