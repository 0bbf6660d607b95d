"""`tsma simulate` bad input: exit status 2 and one clear line, never a traceback."""

import subprocess
import sys

import pytest

from tsma_ros.cli import main


def _csv(path, rows, header="chainage_m,stiffness_n_per_m"):
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return str(path)


def _good_rows(n=40, k="6e7"):
    return [f"{i * 0.545:.3f},{k}" for i in range(n)]


def _run(args, capsys):
    code = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


@pytest.mark.parametrize(
    "case, rows, header, needle",
    [
        ("missing column", _good_rows(), "chainage_m,k", "missing column"),
        ("nan", _good_rows()[:10] + ["5.45,nan"] + _good_rows()[11:], None, "NaN"),
        ("non-positive", _good_rows()[:10] + ["5.45,0"] + _good_rows()[11:], None, "> 0"),
        ("non-uniform", _good_rows()[:10] + ["5.60,6e7"] + _good_rows()[11:], None, "not uniform"),
        ("too short", _good_rows(30), None, "at least 31"),
    ],
)
def test_bad_profile_csv(tmp_path, capsys, case, rows, header, needle):
    p = _csv(tmp_path / "p.csv", rows, header or "chainage_m,stiffness_n_per_m")
    code, err = _run(["simulate", "--profile", p, "--out", str(tmp_path / "o"), "--quiet"], capsys)
    assert code == 2, case
    assert len(err) == 1 and needle in err[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, needle", [
    (["--start-m", "-5"], "outside the profile"),
    (["--end-m", "500"], "outside the profile"),
    (["--profile", "no-such-profile"], "unknown profile"),
])
def test_bad_range_and_name(tmp_path, capsys, args, needle):
    code, err = _run(["simulate", "--out", str(tmp_path / "o"), "--quiet"] + args, capsys)
    assert code == 2 and len(err) == 1 and needle in err[0]


def test_existing_output_needs_force(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    code, err = _run(["simulate", "--out", str(out), "--start-m", "20", "--end-m", "22", "--quiet"], capsys)
    assert code == 2 and "--force" in err[0]
    code, _ = _run(["simulate", "--out", str(out), "--start-m", "20", "--end-m", "22", "--quiet", "--force"],
                   capsys)
    assert code == 0 and (out / "metadata.yaml").exists()


def test_good_csv_profile_runs(tmp_path, capsys):
    p = _csv(tmp_path / "p.csv", _good_rows(60))
    code, _ = _run(["simulate", "--profile", p, "--out", str(tmp_path / "o"), "--quiet"], capsys)
    assert code == 0


def test_exit_code_from_a_real_process(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tsma_ros.cli", "simulate", "--profile", "nope", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_failed_run_leaves_no_complete_looking_bag(tmp_path, monkeypatch):
    from tsma_ros import synthetic
    from tsma_ros.io import bag_writer

    calls = {"n": 0}
    real = bag_writer.BagWriter.write

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 100:
            raise OSError("disk full")
        return real(self, *a, **k)

    monkeypatch.setattr(bag_writer.BagWriter, "write", failing)
    with pytest.raises(OSError):
        main(["simulate", "--out", str(tmp_path / "o"), "--start-m", "20", "--end-m", "30", "--quiet"])
    assert not (tmp_path / "o").exists()
    assert not (tmp_path / "o.partial").exists()
    assert synthetic is not None
