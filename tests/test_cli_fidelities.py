"""``kneefmu fidelities``: the same stance phase at several knee fidelities, one results file each, then the
comparison; end to end at ``ef`` with the knee test double (fast), a fidelity whose run fails (the test double has no
``fidelity`` parameter) not losing the others, and the argument checks (exit 2 before anything runs)."""

import csv

import pytest

from kneefmu.vocabulary import FIDELITIES
from kneefmu_orchestrator.cli import build_parser, main
from kneefmu_orchestrator.results import load_results

pytestmark = pytest.mark.fmu


@pytest.fixture(scope="module")
def fmus(ms_fmu, knee_double_fmu):
    return ["--ms-fmu", str(ms_fmu), "--knee-fmu", str(knee_double_fmu)]


def _options(command: str) -> set[str]:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return {s for a in sub.choices[command]._actions for s in a.option_strings}


def test_run_and_fidelities_share_the_run_options():
    assert _options("run") - {"--fidelity", "--vtk"} == _options("fidelities") - {"--fidelities"}


def test_fidelities_ef_end_to_end(tmp_path, capsys, fmus):
    out = tmp_path / "fid"
    assert main(["fidelities", "level-walking", "--fidelities", "ef", "--pct", "5,7", *fmus, "--out", str(out),
                 "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "== knee fidelity ef" in text and "compare (level-walking, 2 instants): A = " in text
    res = load_results(out / "run_ef.h5")
    assert list(res.pct) == [5.0, 7.0] and all(r.status == "converged" for r in res.instants)
    assert res.options["fidelity"] == "ef"
    for name in ("compare.csv", "compare_loads.png", "compare_muscles.png", "summary.csv"):
        assert (out / name).is_file(), name
    rows = {r["quantity"]: r for r in csv.DictReader((out / "compare.csv").open())}
    assert rows["run A"]["note"].endswith("run_ef.h5") and rows["quadriceps"]["at_pct_a"] in ("5", "7")


def test_a_failed_fidelity_keeps_the_others(tmp_path, capsys, fmus):
    """fe-isotropic cannot run on the test double (no ``fidelity`` parameter): exit 1, the ef results written and
    compared, the failure named in the output and in compare.csv."""
    out = tmp_path / "fid"
    assert main(["fidelities", "level-walking", "--fidelities", "ef,fe-isotropic", "--pct", "5", *fmus, "--out",
                 str(out), "--quiet"]) == 1
    text = capsys.readouterr().out
    assert "failed: knee fidelity fe-isotropic: run failed: ModelError" in text
    assert (out / "run_ef.h5").is_file() and not (out / "run_fe-isotropic.h5").exists()
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert rows[1]["quantity"] == "note" and "knee fidelity fe-isotropic: run failed" in rows[1]["note"]


def test_bad_arguments_exit_2_before_anything_runs(tmp_path, capsys, fmus):
    out = tmp_path / "fid"
    assert main(["fidelities", "level-walking", "--fidelities", "ef,fe-foo", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "'--fidelities'" in err and "fe-foo" in err and ", ".join(FIDELITIES) in err, err
    assert main(["fidelities", "level-walking", "--fidelities", "ef,ef", "--out", str(out)]) == 2
    assert "'--fidelities'" in capsys.readouterr().err and not out.exists()
    # an existing results file of a later fidelity is refused before the first fidelity runs
    out.mkdir()
    (out / "run_fe-fibril.h5").write_bytes(b"not yours")
    assert main(["fidelities", "level-walking", "--fidelities", "ef,fe-fibril", "--pct", "5", *fmus, "--out",
                 str(out)]) == 2
    assert "run_fe-fibril.h5" in capsys.readouterr().err and not (out / "run_ef.h5").exists()
