import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from linesam.backends import available
from linesam.cli import main


def _run(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_help_on_every_subcommand():
    for sub in ([], ["run"], ["backends"]):
        r = subprocess.run([sys.executable, "-m", "linesam", *sub, "--help"],
                           capture_output=True, text=True, check=False)
        assert r.returncode == 0 and "usage:" in r.stdout


def test_run_end_to_end_short(tmp_path, capsys):
    out = tmp_path / "o"
    code, _stdout, _ = _run(["run", "--steps", "15", "--out", str(out), "--quiet"], capsys)
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["seed"] == 0 and set(res["conditions"]) == {"low_noise", "heavy_noise"}
    for cond in res["conditions"].values():
        assert set(cond["backends"]) == {"kf", "phd"}
        for b in cond["backends"].values():
            assert len(b["steps"]) == 15
            row = b["steps"][-1]
            for key in ("rmse_dh", "n_lines", "found", "spurious", "ospa"):
                assert key in row
            assert "time_s" not in row and "mean_time_per_step_ms" not in b["summary"]
            assert 0 <= row["found"] <= 5
            assert b["summary"]["final_found"] == row["found"]
    for cond in res["timing"].values():  # wall-clock times: apart, in one block
        for t in cond.values():
            assert len(t["step_time_s"]) == 15 and min(t["step_time_s"]) > 0
            assert t["summary"]["max_time_per_step_ms"] >= t["summary"]["mean_time_per_step_ms"]
            assert t["summary"]["diag_result_time_s"] >= 0  # the back-end's result(), timed
    assert not any("diag_result_time_s" in b["summary"] for cond in res["conditions"].values()
                   for b in cond["backends"].values())
    low = res["conditions"]["low_noise"]["backends"]["kf"]["steps"][-1]
    assert low["rmse_dh"] < 0.5 and low["found"] >= 2
    for name in ("fig_low_noise_parameter_space.png", "fig_low_noise_visibility.png",
                 "fig_low_noise_rmse.png", "fig_heavy_noise_parameter_space.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    report = (out / "report.md").read_text()
    assert "d_h(a, b)" in report and "| kf |" in report and "fig_low_noise_rmse.png" in report
    assert report.count("## Condition `") == 2 and "time/step (ms)" in report
    assert "overlaps the landmark" in report and "within 0.5 m" in report
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    csv_lines = (out / "steps.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 2 * 2 * 15


def test_same_seed_same_results_byte_for_byte_but_the_timing_block(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for o in (a, b):
        assert _run(["run", "--preset", "slam", "--steps", "8", "--conditions", "slam",
                     "--out", str(o), "--quiet"], capsys)[0] == 0
    ta, tb = ((o / "results.json").read_text() for o in (a, b))
    cut = ',\n "timing": '  # the last top-level key: everything before it is deterministic
    assert ta.count(cut) == tb.count(cut) == 1
    head_a, tail_a = ta.split(cut)
    head_b, _ = tb.split(cut)
    assert head_a == head_b and head_a.count("time") == head_a.count("time_per") == 0
    ja, jb = json.loads(ta), json.loads(tb)
    assert list(ja)[-1] == "timing" and set(ja["timing"]["slam"]) == set(available())
    assert json.loads("{" + cut[2:] + tail_a)["timing"].keys() == jb["timing"].keys()
    ja.pop("timing")
    assert json.dumps(ja, indent=1) + "\n" == head_a + "\n}\n"


def test_many_seeds_and_resume(tmp_path, capsys):
    out = tmp_path / "m"
    args = ["run", "--seeds", "0-1", "--steps", "6", "--jobs", "1", "--out", str(out), "--quiet"]
    assert _run(args, capsys)[0] == 0
    agg = json.loads((out / "aggregate.json").read_text())
    assert agg["n_seeds"] == 2 and agg["seeds"] == [0, 1]
    stats = agg["conditions"]["low_noise"]["kf"]["final_found"]
    assert {"mean", "std", "min", "max"} <= set(stats)
    runs = sorted((out / "runs").iterdir())
    assert [p.name for p in runs] == ["seed-0000.json", "seed-0001.json"]
    mtime = runs[0].stat().st_mtime_ns
    assert _run(args, capsys)[0] == 0
    assert runs[0].stat().st_mtime_ns == mtime  # skipped: same config digest
    assert (out / "summary.csv").read_text().count("\n") == 1 + 2 * 2 * 2
    assert (out / "fig_seeds_low_noise_rmse.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[arena.sonar]\nfov_deg = 500\n", "arena.sonar.fov_deg"),
        ("[arena.sonar]\nbogus = 1\n", "unknown key arena.sonar.bogus"),
        ("[backends.phd]\nmerge_threshold = 'x'\n", "backends.phd.merge_threshold"),
        ("[backends.nope]\n", "unknown back-end 'nope'"),
        ("seed = -3\n", "seed"),
        ("[arena\n", "line 1"),
    ],
)
def test_bad_config_is_one_line_error(tmp_path, capsys, toml, message):
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    out = tmp_path / "o"
    code, _, err = _run(["run", "--config", str(cfg), "--out", str(out)], capsys)
    assert code == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_unknown_backend_and_unwritable_out(tmp_path, capsys):
    code, _, err = _run(["run", "--backends", "kf,xyz", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "unknown back-end 'xyz'" in err
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions: use a path under a file
            target = tmp_path / "file"
            target.write_text("x")
            dest = target / "sub"
        else:
            dest = ro / "sub"
        code, _, err = _run(["run", "--steps", "3", "--out", str(dest)], capsys)
        assert code == 2 and "cannot be written" in err and err.count("\n") == 1
    finally:
        os.chmod(ro, 0o700)


def test_bad_seeds_argument(tmp_path, capsys):
    code, _, err = _run(["run", "--seeds", "5-2", "--out", str(tmp_path)], capsys)
    assert code == 2 and "--seeds" in err


def test_backends_listing(capsys):
    code, out, _ = _run(["backends"], capsys)
    assert code == 0 and "kf" in out and "phd" in out


def test_no_partial_results_when_failing(tmp_path, monkeypatch, capsys):
    import linesam.report.outputs as outputs

    def boom(*a, **k):
        raise RuntimeError("figure failure")

    monkeypatch.setattr(outputs, "figures_for", boom)
    out = tmp_path / "o"
    with pytest.raises(RuntimeError):
        main(["run", "--steps", "3", "--out", str(out), "--quiet"])
    assert not (out / "results.json").exists() and not (out / "report.md").exists()
    assert not Path(out).exists()  # the failed run created it: removed with what it wrote


def test_bad_jobs_and_seed(tmp_path, capsys):
    code, _, err = _run(["run", "--seeds", "0-1", "--jobs", "0", "--out", str(tmp_path)], capsys)
    assert code == 2 and "--jobs" in err
    code, _, err = _run(["run", "--seed", "-4", "--out", str(tmp_path)], capsys)
    assert code == 2 and "--seed" in err


def test_a_multi_line_error_message_is_printed_on_one_line(monkeypatch, capsys):
    """A LinesamError whose text carries a library's multi-line message (e.g. GTSAM's
    indeterminant-system text) is still one line on stderr, exit 2."""
    import linesam.cli.backends as cmd
    from linesam.errors import EstimationError

    def boom(args):
        raise EstimationError("step 3: iSAM2 update failed:\n  Indeterminant linear system\n"
                              "  near variable x3")

    monkeypatch.setattr(cmd, "cmd_backends", boom)
    assert main(["backends"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "near variable x3" in err


def test_a_failed_command_leaves_no_output_folder_it_created(tmp_path, capsys):
    """solve-graph on a missing file and marina without logs: exit 2, and the --out folder the
    command would have created does not exist afterwards."""
    out1, out2 = tmp_path / "o1", tmp_path / "o2"
    assert main(["solve-graph", str(tmp_path / "nothere.txt"), "--out", str(out1)]) == 2
    assert main(["marina", "--simulate-sonar", "--nav", str(tmp_path / "none"),
                 "--out", str(out2)]) == 2
    err = capsys.readouterr().err
    assert not out1.exists() and not out2.exists()
    assert "linesam data fetch stpere" in err


def test_an_existing_output_folder_is_kept_on_failure(tmp_path):
    out = tmp_path / "keep"
    out.mkdir()
    assert main(["solve-graph", str(tmp_path / "nothere.txt"), "--out", str(out)]) == 2
    assert out.is_dir()
