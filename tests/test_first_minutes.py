"""benchmarks/first_minutes.py: its probe leaves the run as it is, and reads what it says."""

import csv

import pytest

from reshil import cli
from tests.conftest import tiny  # noqa: F401

from conftest import load_benchmark



def _module():
    return load_benchmark("first_minutes")


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_a_probed_run_is_the_run_train_makes(tiny, tmp_path, capsys):  # noqa: F811
    first_minutes = _module()
    _, probes = first_minutes.run_one("res_hil", tiny, 0, 1.0, 3, tmp_path / "probed")
    code = cli.main(["train", "res_hil", "seed=0", "budget_minutes=1.0",
                     "evaluation.every_minutes=1", *tiny, "--out", str(tmp_path / "plain"),
                     "--quiet"])
    assert code == 0, capsys.readouterr().err
    probed, plain = _rows(tmp_path / "probed" / "metrics.csv"), \
        _rows(tmp_path / "plain" / "metrics.csv")
    assert len(probed) == len(plain) == 3
    for ours, theirs in zip(probed, plain):
        ours.pop("wall_s"), theirs.pop("wall_s")
        assert ours == theirs
    # one update a transition once 20 are stored (two batches of 10): 50, every third probed
    assert int(plain[-1]["updates"]) == 50
    assert [int(p["update"]) for p in probes] == list(range(0, 50, 3))
    # zero init: the first residual is exactly zero, so the critic sees no gain in it
    assert probes[0]["residual_online"] == probes[0]["residual_demo"] == 0.0
    assert probes[0]["q_gain"] == 0.0
    assert probes[-1]["residual_online"] > 0
    assert all(p["grad_rl"] >= 0 and p["grad_bc"] >= 0 and p["loss_qvalue"] >= 0
               for p in probes)


def test_a_finished_run_is_read_back_not_rerun(tiny, tmp_path, monkeypatch):  # noqa: F811
    first_minutes = _module()
    rows, probes = first_minutes.run_one("res_hil", tiny, 0, 1.0, 10, tmp_path / "run")
    monkeypatch.setattr(first_minutes.train, "train",
                        lambda *a, **k: pytest.fail("a finished run ran again"))
    again_rows, again_probes = first_minutes.run_one("res_hil", tiny, 0, 1.0, 10,
                                                     tmp_path / "run")
    assert again_probes == probes
    assert [r["success_rate"] for r in again_rows] == \
        [pytest.approx(float(r["success_rate"])) for r in rows]
    table = first_minutes.summary({0: (again_rows, again_probes)})
    assert table.splitlines()[0].startswith("| minute | success per seed")
