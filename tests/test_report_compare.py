"""Two runs side by side (``kneefmu report/validate RUN.h5 --compare OTHER.h5``, kneefmu_orchestrator.compare) on
small synthetic results files (no coupled simulation): labels by rotation mode, the same-inputs check (exit 2),
peaks of known curves in compare.csv, gaps at failed instants, the figures and the validation side by side."""

import csv

import h5py
import numpy as np
import pytest

from kneefmu.resources import gait_input_path
from kneefmu.stance.csv_format import load_stance_csv
from kneefmu.stance.inputs import GRAVITY
from kneefmu.stance.resampling import resample
from kneefmu.vocabulary import TISSUE_OUTPUT_KEYS, ZONES
from kneefmu_orchestrator.cli import main
from kneefmu_orchestrator.compare import FREE, PRESCRIBED, make_compare, run_curves, run_label
from kneefmu_orchestrator.instant_result import InstantResult
from kneefmu_orchestrator.results import ResultsFile, load_results

PCT = np.arange(0.0, 100.1, 10.0)
MS_MUSCLES = ("vasmed_r", "vaslat_r", "vasint_r", "recfem_r", "semimem_r", "semiten_r", "bflh_r", "bfsh_r",
              "gasmed_r", "gaslat_r", "soleus_r")
KNEE_MUSCLES = MS_MUSCLES[:-1]
FREE_STRATEGY, PRESCRIBED_STRATEGY = "fixed-point + free-rotations", "fixed-point"


def _gauss(x, a, m, s=10.0):
    return a * np.exp(-(x - m) ** 2 / (2 * s * s))


def _tissue_outputs(scale, total):
    """Given numbers for the report layer (not physics): every tissue output a multiple of the total tibial load
    curve ``total`` (BW): sigma_max = scale (1 + zone) MPa/BW, sigma_min = -2 scale MPa/BW, strain_max =
    0.01 scale (1 + zone)/BW, zone = 0, 1, 2 superficial to deep; scale 0: the zeros the knee FMU writes at ef."""
    f = {"sigma_max": 1e6, "sigma_min": -2e6, "strain_max": 0.01}
    return {name: scale * f[q] * (1 + ZONES.index(z) if q != "sigma_min" else 1) * total
            for name, _, _, z, q in TISSUE_OUTPUT_KEYS}


def _instant(j, pct, bw, peak, peak_pct, strategy, status="converged", tib=True, contact=None, tissue=None):
    """Tibial load (BW): medial = 0.6 and lateral = 0.4 of a gaussian of height ``peak`` at ``peak_pct``."""
    total = _gauss(pct, peak, peak_pct) + 0.2
    knee = {"tf_F": 0.8 * total * bw, "tf_med_F": 0.5 * total * bw, "tf_lat_F": 0.3 * total * bw,
            "pf_F": _gauss(pct, 0.5, 80.0) * bw, "lig_ACL": 0.1 * peak * bw + pct, "lig_PCL": 5.0,
            "lig_MCLs": 20.0, "lig_MCLd": 10.0, "lig_MCLp": 5.0, "lig_LCL": 15.0, "lig_PT": 300.0,
            "lig_ACLam1": 1.0,     # a bundle: not a group of its own
            "q_knee_add_r_eq": np.radians(2.0 * np.sin(np.pi * pct / 100.0)),        # max 2 deg at 50 %
            "q_knee_rot_r_eq": np.radians(-5.0 + 0.1 * pct)}                        # min -5 at 0, max 5 at 100
    if tib:
        knee |= {"tib_F": total * bw, "tib_med_F": 0.6 * total * bw, "tib_lat_F": 0.4 * total * bw}
    if contact is not None:                 # area (m²) and peak pressure (Pa): scaled copies of the tibial curve
        knee |= {"tf_med_area": contact * 1e-4 * total, "tf_med_p_peak": contact * 2e6 * total,
                 "pf_area": 2e-4 + 0.0 * pct, "pf_p_peak": 3e6 + 0.0 * pct}
    if tissue is not None:
        knee |= _tissue_outputs(tissue, total)
    ms = {f"F_{m}": 100.0 for m in MS_MUSCLES} | {"F_vasmed_r": 100.0 + _gauss(pct, 0.5, peak_pct) * bw}
    return InstantResult(index=j, pct=pct, status=status, reason="" if status == "converged" else "no luck",
                         iterations=3, strategy=strategy, ms_solves=4, residual_moment=0.1, residual_force=1.0,
                         U_history=np.full((3, 3), 0.1), force_change_history=np.ones(3),
                         F_in_history=np.ones((3, 2)), F_out_history=np.ones((3, 2)), knee_muscles=KNEE_MUSCLES,
                         ms_outputs=ms, knee_outputs=knee, timings={"wall": 1.0, "knee": 0.5, "ms": 0.2},
                         tibia_equilibrium_error=0.0)


def _results_file(path, free_rotations=None, strategies=None, peak=2.5, peak_pct=20.0, activity="level-walking",
                  pct=PCT, failed=(), mass=None, tib=True, fidelity=None, contact=None, tissue=None):
    inputs = resample(load_stance_csv(gait_input_path("level_walking")), list(pct))
    if mass is not None:
        inputs.body_mass_kg = mass
    rf = ResultsFile.create(path, inputs=inputs, activity=activity, input_file="x.csv",
                            options={"free_rotations": free_rotations, "method": "fixed-point"}
                            | ({} if fidelity is None else {"fidelity": fidelity}),
                            muscles=MS_MUSCLES, knee_muscles=KNEE_MUSCLES)
    bw = inputs.body_mass_kg * GRAVITY
    default = PRESCRIBED_STRATEGY if free_rotations is False else FREE_STRATEGY
    for j, p in enumerate(pct):
        s = (strategies or {}).get(float(p), default)
        rf.write_instant(_instant(j, float(p), bw, peak, peak_pct, s, "failed" if p in failed else "converged",
                                  tib, contact, tissue))
    return path


def _mkdir_results(path, **kw):
    path.parent.mkdir(parents=True, exist_ok=True)
    return _results_file(path, **kw)


def _rows(path):
    return {r["quantity"]: r for r in csv.DictReader(path.open())}


# --------------------------------------------------------------------------------------------------------------
def test_labels_by_rotation_mode(tmp_path):
    free = load_results(_results_file(tmp_path / "free.h5"))
    lab = run_label(free)
    assert lab.mode == FREE and lab.mode_text == "knee's own rotations" and not lab.other_mode_pct
    assert lab.text == "knee's own rotations — free.h5"
    presc = load_results(_results_file(tmp_path / "presc.h5", free_rotations=False))
    assert run_label(presc, "B").mode_text == "prescribed rotations"
    mixed = load_results(_results_file(tmp_path / "mixed.h5", free_rotations=False,
                                       strategies={0.0: FREE_STRATEGY, 90.0: "relaxation + free-rotations"}))
    lab = run_label(mixed)
    assert lab.mode == PRESCRIBED and lab.other_mode_pct == [0.0, 90.0] and lab.other_mode == FREE
    assert lab.mode_text == "prescribed rotations, mixed: knee's own rotations at 0, 90 % (retries)"
    assert "(mixed)" in lab.short
    # a default (free) run with one instant retried with prescribed rotations
    back = load_results(_results_file(tmp_path / "back.h5", strategies={50.0: PRESCRIBED_STRATEGY}))
    assert run_label(back).mode_text == "knee's own rotations, mixed: prescribed rotations at 50 % (retries)"
    # a failed instant in the other mode does not make the run mixed
    failed = load_results(_results_file(tmp_path / "f.h5", free_rotations=False, strategies={40.0: FREE_STRATEGY},
                                        failed=(40.0,)))
    assert run_label(failed).mode_text == "prescribed rotations"
    # no strategy stored: the options say the mode (None = the default, the knee's own)
    bare = load_results(_results_file(tmp_path / "bare.h5", strategies={p: "" for p in PCT}))
    assert run_label(bare).mode_text == FREE


def test_mismatch_is_an_error_naming_what_differs(tmp_path, capsys):
    a = _results_file(tmp_path / "a.h5")
    cases = {"activity 'level-walking' vs 'stair-ascent'": _results_file(tmp_path / "stair.h5",
                                                                         activity="stair-ascent"),
             "instants (pct)": _results_file(tmp_path / "pct.h5", pct=np.arange(0.0, 100.1, 20.0)),
             "/inputs body_mass_kg": _results_file(tmp_path / "mass.h5", mass=80.0)}
    other = _results_file(tmp_path / "moments.h5")
    with h5py.File(other, "a") as f:
        f["inputs/moments"][3, 3] += 1.0                    # knee flexion moment at 30 %
    cases["/inputs/moments differ (largest |difference| 1 at 30 %, column knee_flex_r_moment)"] = other
    for expected, b in cases.items():
        for cmd in ("report", "validate"):
            out = tmp_path / f"out_{b.stem}_{cmd}"
            assert main([cmd, str(a), "--compare", str(b), "--out", str(out)]) == 2
            err = capsys.readouterr().err
            assert expected in err and "not the same activity and inputs" in err, (cmd, err)
            assert not out.exists()                      # checked before anything is written
    # a stored input hash decides when both files have one
    h1, h2 = _results_file(tmp_path / "h1.h5"), _results_file(tmp_path / "h2.h5", mass=80.0)
    for p, h in ((h1, "abc"), (h2, "abc")):
        with h5py.File(p, "a") as f:
            f.attrs["input_hash"] = h
    assert main(["validate", str(h1), "--compare", str(h2), "--out", str(tmp_path / "h")]) == 0
    with h5py.File(h2, "a") as f:
        f.attrs["input_hash"] = "abd"
    assert main(["validate", str(h1), "--compare", str(h2), "--out", str(tmp_path / "h")]) == 2
    assert "input hash abc vs abd" in capsys.readouterr().err


def test_csv_peaks_ratio_and_gaps(tmp_path):
    a = _results_file(tmp_path / "free.h5", peak=2.5, peak_pct=20.0)
    b = _results_file(tmp_path / "presc.h5", free_rotations=False, peak=4.0, peak_pct=70.0, failed=(20.0,),
                      strategies={90.0: FREE_STRATEGY}, tib=False)
    _, text = make_compare(a, b, tmp_path / "cmp")
    rows = _rows(tmp_path / "cmp" / "compare.csv")
    assert rows["run A"]["note"] == "knee's own rotations — free.h5"
    assert rows["run B"]["note"].startswith("prescribed rotations, mixed: knee's own rotations at 90 %")
    tot = rows["total tibial load"]
    assert (tot["output_a"], tot["output_b"]) == ("tib_F", "tf_F")         # B has no tib_F: cartilage only
    assert float(tot["peak_a"]) == pytest.approx(2.7, abs=1e-3) and tot["at_pct_a"] == "20"
    assert float(tot["peak_b"]) == pytest.approx(0.8 * 4.2, abs=1e-3) and tot["at_pct_b"] == "70"
    assert float(tot["ratio_b_a"]) == pytest.approx(0.8 * 4.2 / 2.7, abs=1e-3)
    assert "A's peak instant 20 % is left out in B" in tot["note"] and "B failed at 20 % (left out)" in tot["note"]
    med = rows["medial tibial load"]
    assert float(med["peak_a"]) == pytest.approx(0.6 * 2.7, abs=1e-3)
    assert float(med["peak_b"]) == pytest.approx(0.5 * 4.2, abs=1e-3)
    assert float(rows["PF contact"]["peak_a"]) == pytest.approx(0.5, abs=1e-3)
    assert rows["PF contact"]["at_pct_b"] == "80" and rows["PF contact"]["ratio_b_a"] == "1.000"
    quad = rows["quadriceps"]
    bw = load_results(a).body_weight
    assert float(quad["peak_a"]) == pytest.approx(0.5 + 400.0 / bw, abs=1e-3) and quad["at_pct_a"] == "20"
    mcl = rows["MCL ligament"]
    assert mcl["output_a"] == "lig_MCLs + lig_MCLd + lig_MCLp" and float(mcl["peak_a"]) == pytest.approx(35 / bw,
                                                                                                       abs=1e-3)
    assert "ACLam1 ligament" not in rows and "PT ligament" in rows
    add = rows["knee ab/adduction, max"]
    assert add["unit"] == "deg" and float(add["peak_a"]) == pytest.approx(2.0) and add["at_pct_a"] == "50"
    rot_min = rows["knee rotation, min"]
    assert float(rot_min["peak_a"]) == pytest.approx(-5.0) and rot_min["at_pct_a"] == "0"
    assert float(rows["knee rotation, max"]["peak_b"]) == pytest.approx(5.0)
    assert "B failed at 20 %" in text and "A = knee's own rotations — free.h5" in text
    # the failed instant is a gap (NaN) in B's curve, not in A's
    cb = run_curves(load_results(b))["total tibial load"].values
    assert np.isnan(cb[2]) and np.isfinite(np.delete(cb, 2)).all()


def test_cli_writes_figures_and_validation_side_by_side(tmp_path, capsys):
    a = _results_file(tmp_path / "free.h5")
    b = _results_file(tmp_path / "presc.h5", free_rotations=False, peak=4.0, peak_pct=70.0)
    out = tmp_path / "val"
    assert main(["validate", str(a), "--compare", str(b), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "validation side by side" in text and "goals met: A" in text
    names = ("compare_loads.png", "compare_muscles.png", "compare_ligaments.png", "compare_rotations.png",
             "compare.csv", "validation_compare.csv", "validation.csv")
    for name in names:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader((out / "validation_compare.csv").open()))
    assert rows[0]["quantity"] == "run A" and rows[1]["reference"].startswith("prescribed rotations")
    peak = next(r for r in rows if r["quantity"] == "total tibial load, stance peak")
    assert (peak["model_pct_a"], peak["model_pct_b"]) == ("20.0", "70.0")
    assert float(peak["model_peak_b"]) == pytest.approx(4.2, abs=1e-3) and peak["meets_goal_a"] == "yes"
    rep = tmp_path / "rep"
    assert main(["report", str(a), "--compare", str(b), "--out", str(rep)]) == 0
    assert "compare (level-walking, 11 instants)" in capsys.readouterr().out
    for name in names[:5] + ("summary.csv",):
        assert (rep / name).is_file(), name
    assert not (rep / "validation_compare.csv").exists()


def test_two_knee_fidelities_side_by_side(tmp_path):
    """ef vs fe-isotropic: the labels name the fidelity, and the contact areas and peak pressures are compared."""
    a = _results_file(tmp_path / "ef.h5", contact=1.0)
    b = _results_file(tmp_path / "fe.h5", fidelity="fe-isotropic", contact=0.5)
    files, text = make_compare(a, b, tmp_path / "cmp")
    names = {f.name for f in files}
    assert {"compare_contact_areas.png", "compare_peak_pressures.png"} <= names
    rows = _rows(tmp_path / "cmp" / "compare.csv")
    assert rows["run A"]["note"] == "knee's own rotations — ef.h5"
    assert rows["run B"]["note"] == "knee's own rotations, knee fe-isotropic — fe.h5"
    area = rows["medial TF contact area"]
    assert area["unit"] == "mm²" and area["output_a"] == "tf_med_area"
    assert float(area["peak_a"]) == pytest.approx(100.0 * 2.7, rel=1e-3) and area["at_pct_a"] == "20"
    assert float(area["ratio_b_a"]) == pytest.approx(0.5, rel=1e-9)
    pk = rows["medial TF peak pressure"]
    assert pk["unit"] == "MPa" and float(pk["peak_a"]) == pytest.approx(2.0 * 2.7, rel=1e-3)
    assert float(rows["PF peak pressure"]["peak_b"]) == pytest.approx(3.0)
    assert "lateral TF contact area" not in rows                # in neither file
    assert "knee fe-isotropic" in text


# --------------------------------------------------------------------------------------------------------------
# three and more runs
# --------------------------------------------------------------------------------------------------------------
def _peak_from_file(path, output, per_bw=True, sign=1.0):
    """(peak, % stance) of a knee output over the converged instants, read from the file (not via compare)."""
    res = load_results(path)
    ok = np.array([r.status == "converged" for r in res.instants])
    v = sign * np.where(ok, res.series(output, "knee"), np.nan) / (res.body_weight if per_bw else 1.0)
    j = int(np.nanargmax(v))
    return sign * v[j], res.pct[j]


def test_three_runs_side_by_side(tmp_path, capsys):
    """A, B, C: every run's columns in compare.csv (peaks as read from the files), C vs A, labels with the folders
    when the file names are the same, the figures and validation_compare.csv with three runs."""
    from kneefmu_orchestrator.compare import compare_columns, validation_columns

    a = _mkdir_results(tmp_path / "free" / "run.h5", peak=2.5, peak_pct=20.0)
    b = _mkdir_results(tmp_path / "presc" / "run.h5", free_rotations=False, peak=4.0, peak_pct=70.0, failed=(20.0,))
    c = _mkdir_results(tmp_path / "fibril" / "run.h5", fidelity="fe-fibril", peak=3.0, peak_pct=50.0, contact=0.5)
    out = tmp_path / "cmp"
    assert main(["validate", str(a), "--compare", str(b), str(c), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "goals met: A" in text and ", C " in text
    names = ("compare_loads.png", "compare_muscles.png", "compare_ligaments.png", "compare_contact_areas.png",
             "compare_peak_pressures.png", "compare_rotations.png", "compare.csv", "validation_compare.csv")
    for name in names:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not (out / "compare_tissue.png").exists()              # no run has tissue outputs
    with (out / "compare.csv").open() as fh:
        assert tuple(next(csv.reader(fh))) == compare_columns("ABC")
    assert compare_columns("ABC")[-5:] == ("ratio_b_a", "difference_b_a", "ratio_c_a", "difference_c_a", "note")
    rows = _rows(out / "compare.csv")
    labels = [rows[f"run {x}"]["note"] for x in "ABC"]
    assert labels == ["knee's own rotations — free/run.h5", "prescribed rotations — presc/run.h5",
                      "knee's own rotations, knee fe-fibril — fibril/run.h5"]
    tot = rows["total tibial load"]
    for x, path in zip("abc", (a, b, c)):
        peak, at = _peak_from_file(path, "tib_F")
        assert float(tot[f"peak_{x}"]) == pytest.approx(peak, abs=1e-3) and float(tot[f"at_pct_{x}"]) == at
        assert tot[f"output_{x}"] == "tib_F"
    assert (tot["at_pct_a"], tot["at_pct_b"], tot["at_pct_c"]) == ("20", "70", "50")
    pa, pc = _peak_from_file(a, "tib_F")[0], _peak_from_file(c, "tib_F")[0]
    assert float(tot["ratio_c_a"]) == pytest.approx(pc / pa, abs=1e-3)
    assert float(tot["difference_c_a"]) == pytest.approx(pc - pa, abs=1e-3)
    assert "A's peak instant 20 % is left out in B" in tot["note"] and "B failed at 20 % (left out)" in tot["note"]
    area = rows["medial TF contact area"]                          # only in C
    assert area["peak_a"] == area["peak_b"] == "" and "not in A's results file" in area["note"]
    assert float(area["peak_c"]) == pytest.approx(1e6 * _peak_from_file(c, "tf_med_area", per_bw=False)[0],
                                                  rel=1e-4)
    rot_min = rows["knee rotation, min"]
    assert [float(rot_min[f"peak_{x}"]) for x in "abc"] == pytest.approx([-5.0] * 3)
    vrows = list(csv.DictReader((out / "validation_compare.csv").open()))
    assert tuple(vrows[0]) == validation_columns("ABC")
    assert [r["reference"] for r in vrows[:3]] == labels
    peak = next(r for r in vrows if r["quantity"] == "total tibial load, stance peak")
    assert (peak["model_pct_a"], peak["model_pct_b"], peak["model_pct_c"]) == ("20.0", "70.0", "50.0")


def test_third_file_with_other_inputs_is_refused(tmp_path, capsys):
    a = _results_file(tmp_path / "a.h5")
    b = _results_file(tmp_path / "b.h5", free_rotations=False)
    bad = _results_file(tmp_path / "heavier.h5", mass=80.0)
    out = tmp_path / "out"
    assert main(["report", str(a), "--compare", str(b), str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "run C (heavier.h5) and run A are not the same activity and inputs" in err, err
    assert str(bad) in err and "/inputs body_mass_kg" in err and "'--compare'" in err
    assert not out.exists()                                         # checked before anything is written
    assert main(["report", str(a), "--compare", *[str(b)] * 6, "--out", str(out)]) == 2
    assert "1 to 5 files" in capsys.readouterr().err and not out.exists()


# --------------------------------------------------------------------------------------------------------------
# tissue outputs (the report layer: given numbers in synthetic files, no continuum solve)
# --------------------------------------------------------------------------------------------------------------
def test_tissue_panel_and_rows_report_layer(tmp_path, monkeypatch):
    """compare_tissue.png and the tissue rows of compare.csv from given tissue numbers (:func:`_tissue_outputs`):
    the ef run's zeros are "not computed", left out of the panels (the title says so) and blank in the csv."""
    import kneefmu_orchestrator.compare as compare

    titles = {}
    save = compare.save_figure

    def recording(fig, path):
        titles[path.name] = fig._suptitle.get_text()
        return save(fig, path)

    monkeypatch.setattr(compare, "save_figure", recording)
    a = _results_file(tmp_path / "ef.h5", tissue=0.0)                        # the zeros of the knee FMU at ef
    b = _results_file(tmp_path / "iso.h5", fidelity="fe-isotropic", tissue=1.0, peak=2.0, peak_pct=40.0)
    c = _results_file(tmp_path / "fib.h5", fidelity="fe-fibril", tissue=0.5, peak=2.0, peak_pct=40.0,
                      failed=(60.0,))
    files, text = make_compare(a, [b, c], tmp_path / "cmp")
    assert tmp_path / "cmp" / "compare_tissue.png" in files
    title = titles["compare_tissue.png"]
    assert "left out: A (not computed at knee ef)" in title and "C: knee's own rotations, knee fe-fibril" in title
    rows = _rows(tmp_path / "cmp" / "compare.csv")
    total = 2.2                                                             # peak + 0.2 BW at 40 %
    deep = rows["tibial cartilage medial deep, σ1 largest principal stress"]
    assert deep["unit"] == "MPa" and deep["output_b"] == "cartilage_tibia_medial_deep_sigma_max"
    assert deep["peak_a"] == "" and "A: not computed at knee ef" in deep["note"]
    assert float(deep["peak_b"]) == pytest.approx(3 * total, abs=1e-3) and deep["at_pct_b"] == "40"
    assert float(deep["peak_c"]) == pytest.approx(1.5 * total, abs=1e-3)
    assert deep["ratio_c_a"] == "" and "C failed at 60 % (left out)" in deep["note"]
    comp = rows["patellar cartilage superficial, σ3 most compressive principal stress"]   # its minimum
    assert float(comp["peak_b"]) == pytest.approx(-2 * total, abs=1e-3) and comp["at_pct_b"] == "40"
    strain = rows["femoral cartilage lateral middle, ε1 largest principal strain"]
    assert strain["unit"] == "-" and float(strain["peak_c"]) == pytest.approx(0.5 * 0.02 * total, abs=1e-4)
    assert sum(r["output_b"].startswith("cartilage_") for r in rows.values()) == len(TISSUE_OUTPUT_KEYS)
    assert "compare_tissue.png not written" not in text


def test_no_tissue_outputs_no_tissue_figure(tmp_path):
    """Only ef runs, or a continuum run from a file without tissue outputs: no compare_tissue.png, no error."""
    a = _results_file(tmp_path / "ef.h5", tissue=0.0)
    b = _results_file(tmp_path / "old.h5", fidelity="fe-isotropic")         # written before the tissue outputs
    files, text = make_compare(a, [b, _results_file(tmp_path / "ef2.h5", tissue=0.0)], tmp_path / "cmp")
    assert not (tmp_path / "cmp" / "compare_tissue.png").exists() and "compare_tissue.png not written" in text
    assert {f.name for f in files} >= {"compare_loads.png", "compare.csv"}
    row = _rows(tmp_path / "cmp" / "compare.csv")
    assert not any(q.startswith("tibial cartilage") for q in row)
