"""benchmarks/paper_tables.py: the table builder on fixture CSVs, grid resume, and real
2-run grids on the local pool and on Ray (skipped only when ray is not installed)."""

from __future__ import annotations

import json

import pytest

import reshil
from reshil.config import TrainConfig
from reshil.run_folder import RunFolder

from conftest import load_benchmark


paper_tables = load_benchmark("paper_tables")


def _fixture_run(out, task, method, seed, successes, cycles=None, budget_minutes=20.0,
                 ratio=None):
    """A finished run folder: config.json and one metrics row every 2 minutes (``ratio``:
    the intervention ratio over the run, on every row)."""
    folder = RunFolder(paper_tables.Run(task, method, seed).folder(out))
    folder.write_config(method, TrainConfig(task=task, seed=seed,
                                            budget_minutes=budget_minutes), {})
    cycles = cycles or [None] * len(successes)
    folder.write_metrics([{"transitions": 840 * i, "simulated_minutes": 2.0 * i,
                           "success_rate": s, "mean_cycle_time_s": c,
                           "intervention_ratio": ratio,
                           "intervention_ratio_window": 0.5 / (i + 1)}
                          for i, (s, c) in enumerate(zip(successes, cycles))])


def test_the_claims_table_checks_each_seed_against_the_same_seed(tmp_path):
    vent, cable = "vent_insertion", "cable_2cam"
    for task in (vent, cable):
        # seed 0 of every method: Res-HIL 50% at 10 minutes, below HIL-SERL's 60%; final
        # 90%, above ACT-100's 80%; its ratio 0.2 against HIL-SERL's 0.4; its cycle time
        # 7.0 s at 0 minutes (the base) and 2.0 s at the end
        _fixture_run(tmp_path, task, "res_hil", 0, [0.4] + [0.5] * 5 + [0.9] * 5,
                     cycles=[7.0] + [None] * 9 + [2.0], ratio=0.2)
        _fixture_run(tmp_path, task, "hil_serl", 0, [0.0] + [0.6] * 9 + [0.0], ratio=0.4)
        _fixture_run(tmp_path, task, "resfit", 0, [0.0] * 11, ratio=0.3)
        _fixture_run(tmp_path, task, "naive_res_hil", 0, [0.1] * 11, ratio=0.3)
        _fixture_run(tmp_path, task, "act_100", 0, [0.8] * 11)
    # seed 1: Res-HIL only, its base with no success (no cycle time to compare with)
    _fixture_run(tmp_path, vent, "res_hil", 1, [0.0] * 11, ratio=0.5)
    methods = ["act_100", "hil_serl", "resfit", "naive_res_hil", "res_hil"]
    data = paper_tables.load(tmp_path, [vent, cable], methods, [0, 1])
    text = paper_tables.claims_table(data, [vent, cable], [0, 1])
    cells = [[cell.strip() for cell in line.strip("|").split("|")]
             for line in text.splitlines() if line.startswith("| ") and "Claim" not in line]
    lines = {claim: verdicts for claim, *verdicts in cells}
    assert lines["Res-HIL at or above every other online method after 10 minutes"] == \
        ["0 of 1 (s0 no, s1 not run)", "0 of 1 (s0 no, s1 not run)"]
    assert lines["Res-HIL's final success at or above ACT (100 demos)"][0] == \
        "1 of 1 (s0 yes, s1 not run)"
    assert lines["HIL-SERL fails the cable tasks (final success 0%)"] == \
        ["n/a", "1 of 1 (s0 yes, s1 not run)"]
    assert lines["Res-HIL's intervention ratio over the run below HIL-SERL's"][1] == \
        "1 of 1 (s0 yes, s1 not run)"
    cycle = [claim for claim in lines if claim.startswith("Res-HIL's final cycle time")]
    assert lines[cycle[0]] == ["1 of 1 (s0 yes, s1 ?)", "1 of 1 (s0 yes, s1 not run)"]


def test_the_tables_say_which_commits_dates_and_machines_ran(tmp_path):
    _fixture_run(tmp_path, "peg_in_hole_easy", "res_hil", 0, [1.0] * 11)
    _fixture_run(tmp_path, "peg_in_hole_easy", "res_hil", 1, [1.0] * 11)
    old = RunFolder(paper_tables.Run("peg_in_hole_easy", "res_hil", 1).folder(tmp_path))
    saved = old.read_config()
    del saved["provenance"]  # a run from before config.json recorded it
    (old.path / "config.json").write_text(json.dumps(saved))
    said = paper_tables.provenance(tmp_path, ["peg_in_hole_easy"], ["res_hil"], [0, 1])
    now = reshil.provenance()
    commit = (now["commit"] or "no git checkout")[:7]
    assert said.startswith(f"commits {commit}")
    assert now["utc"][:10] in said and f"{now['machine']['cores']} cores" in said
    assert "1 run(s) from before config.json recorded this" in said


def test_tables_give_the_right_numbers_from_fixture_csvs(tmp_path):
    easy = "peg_in_hole_easy"
    # res_hil: seeds reach 0.9 / 1.0 at 10 minutes (index 5), 1.0 / 0.96 at the end
    _fixture_run(tmp_path, easy, "res_hil", 0, [0.3, 0.5, 0.7, 0.8, 0.9, 0.9, 1, 1, 1, 1, 1],
                 cycles=[None] * 10 + [1.5])
    _fixture_run(tmp_path, easy, "res_hil", 1, [0.3, 0.6, 0.8, 0.9, 1, 1, 1, 1, 1, 1, 0.96],
                 cycles=[None] * 10 + [2.5])
    _fixture_run(tmp_path, easy, "act", 0, [0.36] * 11, cycles=[6.0] * 11)
    data = paper_tables.load(tmp_path, [easy], ["act", "res_hil", "hil_serl"], [0, 1])
    text = paper_tables.tables(data, [easy], ["act", "res_hil", "hil_serl"])
    assert "| Res-HIL | 95 (s0 90, s1 100) [paper 100] |" in text  # after 10 minutes
    assert "| Res-HIL | 98 (s0 100, s1 96) [paper 100] |" in text  # final
    assert "| ACT (20 demos) | 36 (s0 36) [paper 36] |" in text
    assert "| Res-HIL | 2.00 (s0 1.50, s1 2.50) [paper 2.67] |" in text
    assert "| ACT (20 demos) | 6.00 (s0 6.00) [paper 6.37] |" in text
    assert "| HIL-SERL | not run |" in text
    # convergence: the seed mean first reaches 95% at 8 minutes (0.9 and 1.0)
    assert paper_tables.convergence_minutes(data[(easy, "res_hil")]) == 8.0
    ablation = paper_tables.ablation_table(data, easy, ["res_hil", "res_hil_no_bc"])
    assert "| Res-HIL | 98 (s0 100, s1 96) | 8m | 100, 8m |" in ablation
    assert "| w/o BC loss | not run | not run | 20, >30m (not converged) |" in ablation
    assert paper_tables.at_minutes(data[(easy, "act")][0], 10.0)["success_rate"] == 0.36
    paths = paper_tables.figures(data, [easy], ["act", "res_hil"], tmp_path / "figures")
    assert [p.name for p in paths] == [f"{easy}-success_rate.png",
                                       f"{easy}-intervention_ratio.png"]


def test_the_cycle_time_table_averages_over_the_tasks_a_method_has(tmp_path):
    easy, vent = "peg_in_hole_easy", "vent_insertion"
    for seed, cycle in [(0, 1.5), (1, 2.5)]:  # easy: mean 2.0
        _fixture_run(tmp_path, easy, "res_hil", seed, [1.0] * 11, cycles=[None] * 10 + [cycle])
    _fixture_run(tmp_path, vent, "res_hil", 0, [1.0] * 11, cycles=[None] * 10 + [5.0])
    _fixture_run(tmp_path, easy, "hil_serl", 0, [1.0] * 11, cycles=[None] * 10 + [1.0])
    data = paper_tables.load(tmp_path, [easy, vent], ["res_hil", "hil_serl"], [0, 1])
    text = paper_tables.tables(data, [easy, vent], ["res_hil", "hil_serl"])
    cycle_table = text.split("**Cycle time")[1]
    assert f"| Method | {easy} | {vent} | average over these tasks |" in cycle_table
    # (2.0 + 5.0) / 2; the paper's five-task average only when all five tasks are shown
    assert "| Res-HIL | 2.00 (s0 1.50, s1 2.50) [paper 2.67] | 5.00 (s0 5.00) [paper 5.98] | 3.50 |" in cycle_table
    assert "| HIL-SERL | 1.00 (s0 1.00) [paper 2.21] | not run | - |" in cycle_table
    single = paper_tables.tables(data, [easy], ["res_hil"])
    assert "average" not in single


def test_the_vent_s_lenient_table_reads_its_column(tmp_path):
    vent = "vent_insertion"
    _fixture_run(tmp_path, vent, "hil_serl", 0, [0.5] * 11)
    folder = RunFolder(paper_tables.Run(vent, "hil_serl", 0).folder(tmp_path))
    rows = folder.read_metrics()
    rows[-1]["success_rate_lenient"] = 0.9
    folder.write_metrics(rows)
    _fixture_run(tmp_path, vent, "res_hil", 0, [0.5] * 11)  # no lenient column: "-"
    data = paper_tables.load(tmp_path, [vent], ["hil_serl", "res_hil"], [0])
    text = paper_tables.tables(data, [vent], ["hil_serl", "res_hil"])
    lenient = text.split("**Final success counting a lid pushed through")[1]
    assert "| HIL-SERL | 90 (s0 90) [paper 100] |" in lenient
    assert "| Res-HIL | - (s0 -) |" in lenient
    assert "pushed through" not in paper_tables.tables(data, ["peg_in_hole_easy"], ["res_hil"])


def test_a_run_from_before_the_lenient_column_reads_its_final_eval_json(tmp_path):
    vent = "vent_insertion"
    _fixture_run(tmp_path, vent, "res_hil", 0, [0.5] * 11)  # last row: 16,800 transitions
    final = RunFolder(paper_tables.Run(vent, "res_hil", 0).folder(tmp_path)).path / \
        paper_tables.FINAL_EVAL
    final.write_text(json.dumps({"transitions": 8400, "success_rate": 0.5,
                                 "success_rate_lenient": 0.6}))
    data = paper_tables.load(tmp_path, [vent], ["res_hil"], [0])
    assert data[(vent, "res_hil")][0][-1]["success_rate_lenient"] == 0.6
    assert data[(vent, "res_hil")][0][-2].get("success_rate_lenient") is None
    lenient = paper_tables.tables(data, [vent], ["res_hil"]).split("pushed through")[1]
    assert "| Res-HIL | 60 (s0 60) |" in lenient
    # another policy's or another budget's evaluation is refused, not read
    for stale in ({"transitions": 7560, "success_rate": 0.5},
                  {"transitions": 8400, "success_rate": 0.4}):
        final.write_text(json.dumps({**stale, "success_rate_lenient": 0.6}))
        with pytest.raises(ValueError, match="not the final evaluation's episodes"):
            paper_tables.load(tmp_path, [vent], ["res_hil"], [0])


def test_a_claim_without_an_intervention_ratio_cannot_tell(tmp_path):
    easy = "peg_in_hole_easy"
    _fixture_run(tmp_path, easy, "res_hil", 0, [0.5] * 11, ratio=0.2)
    _fixture_run(tmp_path, easy, "hil_serl", 0, [0.5] * 11)  # no ratio logged
    data = paper_tables.load(tmp_path, [easy], ["res_hil", "hil_serl"], [0])
    line = [line for line in paper_tables.claims_table(data, [easy], [0]).splitlines()
            if line.startswith("| Res-HIL's intervention ratio")][0]
    assert line.endswith("| cannot tell (s0 ?) |")


def test_the_compute_table_gives_each_run_s_cpu_minutes(tmp_path):
    easy = "peg_in_hole_easy"
    for seed, timing in ((0, {"cpu_s": 600.0}), (1, {"cpu_s": 900.0}), (2, {})):
        _fixture_run(tmp_path, easy, "res_hil", seed, [0.5] * 11)
        folder = RunFolder(paper_tables.Run(easy, "res_hil", seed).folder(tmp_path))
        (folder.path / "timing.json").write_text(json.dumps({"wall_s": 5000.0, **timing}))
    _fixture_run(tmp_path, easy, "act", 0, [0.4] * 11)  # evaluated, not trained: no row
    text = paper_tables.compute_table(tmp_path, [easy], ["act", "res_hil"], [0, 1, 2])
    # seed 2 predates the count ("-"); the mean is over the seeds that have one
    assert "| Res-HIL | 12.50 (s0 10.00, s1 15.00, s2 -) |" in text
    assert "ACT" not in text


def test_the_status_says_what_is_left_and_its_cpu_minutes(tmp_path, capsys):
    easy, vent = "peg_in_hole_easy", "vent_insertion"

    def timing(run, **seconds):
        (run.folder(tmp_path) / "timing.json").write_text(json.dumps(
            {"transitions": 8400, **seconds}))

    done, stopped = (paper_tables.Run(easy, "res_hil", seed) for seed in (0, 1))
    _fixture_run(tmp_path, easy, "res_hil", 0, [0.5] * 11)  # 20 minutes, 8,400 transitions
    timing(done, cpu_s=840.0, wall_s=8400.0)  # 0.1 CPU s per transition
    _fixture_run(tmp_path, easy, "res_hil", 1, [0.5] * 3)  # stopped at 4 minutes (1,680)
    (stopped.folder(tmp_path) / "checkpoints").mkdir()
    (stopped.folder(tmp_path) / "checkpoints" / "LATEST").write_text("transitions-00001680")
    hil = paper_tables.Run(easy, "hil_serl", 0)
    _fixture_run(tmp_path, easy, "hil_serl", 0, [0.5] * 11)
    timing(hil, wall_s=1680.0)  # no CPU count: its wall clock, 0.2 s per transition
    runs = [paper_tables.Run(task, method, seed) for task in (easy, vent)
            for method in ("act", "res_hil", "hil_serl") for seed in (0, 1, 2)]
    budgets = {easy: 20 * 420, vent: 45 * 420}
    rows = {tuple(cells[:2]): cells[2:] for cells in (
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in paper_tables.grid_status(runs, tmp_path, budgets).splitlines()
        if line.startswith(("| peg", "| vent")))}
    # easy Res-HIL: 6,720 + 8,400 transitions left at 0.1 s = 25.2 minutes
    # (spent: seed 0's 14 CPU minutes; seed 1 has no timing.json: "+")
    assert rows[easy, "res_hil"] == ["s0", "s1 (4 min)", "s2", "14+", "25"]
    # easy HIL-SERL: 2 x 8,400 at 0.2 s from a wall clock, an upper bound
    assert rows[easy, "hil_serl"] == ["s0", "-", "s1, s2", "?", "<= 56"]
    # the vent, nothing run: the same methods' rates on the easy task, 3 x 18,900
    assert rows[vent, "res_hil"] == ["-", "-", "s0, s1, s2", "-", "94*"]
    assert rows[vent, "hil_serl"] == ["-", "-", "s0, s1, s2", "-", "<= 189*"]
    assert rows[vent, "act"] == ["-", "-", "s0, s1, s2", "-", "?"]  # its cost is the base's
    assert paper_tables.main(["--grid", "methods", "--tasks", easy, "--methods", "res_hil",
                              "--out", str(tmp_path), "--status"]) == 0
    assert "| peg_in_hole_easy | res_hil | s0 | s1 (4 min) | s2 | 14+ | 25 |" in \
        capsys.readouterr().out


def test_the_intervention_tables_read_the_first_and_last_2_minutes(tmp_path):
    easy, vent = "peg_in_hole_easy", "vent_insertion"

    def run(task, seed, minutes, humans):
        """A finished run: a row every 2 minutes (and at the budget), its ratio over the
        run from ``humans``, the human transitions up to each row."""
        folder = RunFolder(paper_tables.Run(task, "res_hil", seed).folder(tmp_path))
        folder.write_config("res_hil", TrainConfig(task=task, seed=seed,
                                                   budget_minutes=minutes), {})
        points = sorted({*range(0, int(minutes) + 1, 2), minutes})
        folder.write_metrics([{"transitions": 420 * m, "simulated_minutes": float(m),
                               "success_rate": 0.5,
                               "intervention_ratio": humans(420 * m) / (420 * m) if m else None}
                              for m in points])

    # easy: 420 human transitions in the first 2 minutes, 2,000 by 18, 2,100 by 20
    run(easy, 0, 20, lambda t: {840: 420, 7560: 2000, 8400: 2100}.get(t, t // 4))
    # the vent: 5,000 by 42 minutes, 5,300 by 45 (no row at 43: the last 3 minutes)
    run(vent, 0, 45, lambda t: {17640: 5000, 18900: 5300}.get(t, t // 4))
    data = paper_tables.load(tmp_path, [easy, vent], ["res_hil"], [0])
    text = paper_tables.tables(data, [easy, vent], ["res_hil"])
    rows, title = {}, None
    for line in text.splitlines():
        title = line if line.startswith("**") else title
        if line.startswith("| Res-HIL"):
            rows[title] = line

    def row(start):
        return next(line for title, line in rows.items() if title.startswith(start))

    assert row("**Intervention ratio over the run") == \
        "| Res-HIL | 0.250 (s0 0.250) | 0.280 (s0 0.280) |"  # 2,100 / 8,400; 5,300 / 18,900
    assert row("**Intervention ratio in the first 2") == \
        "| Res-HIL | 0.500 (s0 0.500) | 0.250 (s0 0.250) |"
    # 100 / 840 over 18-20; 300 / 1,260 over 42-45
    assert row("**Intervention ratio in the last 2") == \
        "| Res-HIL | 0.119 (s0 0.119) | 0.238 (s0 0.238) |"
    assert row("**Human transitions") == "| Res-HIL | 2,100 (s0 2,100) | 5,300 (s0 5,300) |"


def test_the_paper_s_five_task_average_is_the_mean_of_its_row():
    for method, average in paper_tables.PAPER["cycle_average"].items():
        row = paper_tables.PAPER["cycle"][method]
        assert len(row) == 5
        assert abs(sum(row.values()) / 5 - average) < 0.01, method


def test_an_unconverged_variant_shows_its_budget(tmp_path):
    _fixture_run(tmp_path, "peg_in_hole_easy", "res_hil_no_bc", 0, [0.2] * 11)
    data = paper_tables.load(tmp_path, ["peg_in_hole_easy"], ["res_hil_no_bc"], [0])
    assert ">20m (not converged)" in paper_tables.ablation_table(
        data, "peg_in_hole_easy", ["res_hil_no_bc"])


def test_resuming_a_grid_runs_only_what_is_missing(tmp_path, monkeypatch):
    easy = "peg_in_hole_easy"
    _fixture_run(tmp_path, easy, "res_hil", 0, [0.5] * 11)  # finished
    partial = paper_tables.Run(easy, "res_hil", 1).folder(tmp_path)
    _fixture_run(tmp_path, easy, "res_hil", 1, [0.5] * 3)  # stopped at 4 minutes ...
    (partial / "checkpoints").mkdir()
    (partial / "checkpoints" / "LATEST").write_text("transitions-00001680")  # ... resumable
    calls = []
    monkeypatch.setattr(paper_tables, "execute",
                        lambda argv, log: calls.append(argv) or {"returncode": 0, "wall_s": 0})
    runs = [paper_tables.Run(easy, "res_hil", seed) for seed in (0, 1, 2)]
    assert [paper_tables.status(r.folder(tmp_path)) for r in runs] == \
        ["done", "partial", "missing"]
    paper_tables.run_grid(runs, tmp_path, ["evaluation.episodes=2"], workers=2, progress=False)
    assert len(calls) == 2
    resumed = next(argv for argv in calls if "--resume" in argv)
    assert resumed[resumed.index("--resume") + 1] == str(partial)
    fresh = next(argv for argv in calls if "--resume" not in argv)
    assert "seed=2" in fresh and "evaluation.episodes=2" in fresh


def test_the_ablation_extends_the_methods_grid_s_runs_to_its_30_minutes(tmp_path,
                                                                        monkeypatch):
    easy = "peg_in_hole_easy"
    assert paper_tables.grid_budget("methods", easy, []) == 20 * 420  # the paper's budget
    assert paper_tables.grid_budget("ablation", easy, []) == 30 * 420
    assert paper_tables.grid_budget("ablation", easy, ["budget_minutes=5"]) == 5 * 420
    assert paper_tables.grid_budget("methods", "vent_insertion", []) == 45 * 420
    # Res-HIL seed 0 finished the methods grid's 20 minutes; seed 1 ran 30 (for the ablation)
    _fixture_run(tmp_path, easy, "res_hil", 0, [0.5] * 11)
    (paper_tables.Run(easy, "res_hil", 0).folder(tmp_path) / "checkpoints").mkdir()
    (paper_tables.Run(easy, "res_hil", 0).folder(tmp_path) / "checkpoints" /
     "LATEST").write_text("transitions-00008400")
    _fixture_run(tmp_path, easy, "res_hil", 1, [0.5] * 15 + [1.0], budget_minutes=30.0)
    runs = [paper_tables.Run(easy, "res_hil", seed) for seed in (0, 1)]
    ablation = {easy: 30 * 420}
    assert [paper_tables.status(r.folder(tmp_path), ablation[easy]) for r in runs] == \
        ["partial", "done"]
    calls = []
    monkeypatch.setattr(paper_tables, "execute",
                        lambda argv, log: calls.append(argv) or {"returncode": 0, "wall_s": 0})
    paper_tables.run_grid(runs, tmp_path, [], workers=1, progress=False, budgets=ablation)
    assert len(calls) == 1 and calls[0][-4:] == [
        "--resume", str(runs[0].folder(tmp_path)), "budget_minutes=30", "--quiet"]
    # the methods tables read both at 20 minutes; the ablation reads seed 1 to its 30
    methods = paper_tables.load(tmp_path, [easy], ["res_hil"], [0, 1], {easy: 20 * 420})
    assert [rows[-1]["transitions"] for rows in methods[(easy, "res_hil")].values()] == \
        [8400, 8400]
    longer = paper_tables.load(tmp_path, [easy], ["res_hil"], [0, 1], ablation)
    assert list(longer[(easy, "res_hil")]) == [1]
    assert longer[(easy, "res_hil")][1][-1]["success_rate"] == 1.0


def test_keep_copies_each_finished_run_s_files_as_it_finishes(tmp_path, monkeypatch):
    easy, results = "peg_in_hole_easy", tmp_path / "results"

    def execute(argv, log):  # "trains" the run: seed 1 fails, seed 0 finishes
        seed = int(next(item for item in argv if item.startswith("seed=")).split("=")[1])
        if seed == 1:
            return {"returncode": 1, "wall_s": 0}
        _fixture_run(tmp_path / "runs", easy, "res_hil", seed, [0.5] * 11)
        paper_tables.files.atomic_write_json(
            paper_tables.Run(easy, "res_hil", seed).folder(tmp_path / "runs") / "timing.json",
            {"wall_s": 1.0})
        return {"returncode": 0, "wall_s": 0}

    monkeypatch.setattr(paper_tables, "execute", execute)
    runs = [paper_tables.Run(easy, "res_hil", seed) for seed in (0, 1)]
    paper_tables.run_grid(runs, tmp_path / "runs", [], workers=1, progress=False,
                          results_folder=results)
    kept = runs[0].folder(results)
    assert sorted(path.name for path in kept.iterdir()) == sorted(paper_tables.KEPT_FILES)
    assert (kept / "metrics.csv").read_bytes() == \
        (runs[0].folder(tmp_path / "runs") / "metrics.csv").read_bytes()
    assert not runs[1].folder(results).exists()  # a failed run is not kept
    # the kept files alone rebuild the tables
    data = paper_tables.load(results, [easy], ["res_hil"], [0, 1])
    assert list(data[(easy, "res_hil")]) == [0]


def _two_act_runs(tiny_overrides, tmp_path, **kwargs):  # noqa: F811
    runs = [paper_tables.Run("peg_in_hole_easy", "act", seed) for seed in (0, 1)]
    results = paper_tables.run_grid(runs, tmp_path, tiny_overrides, progress=False, **kwargs)
    assert [results[r]["returncode"] for r in runs] == [0, 0], [
        r.log(tmp_path).read_text() for r in runs]
    assert all(paper_tables.status(r.folder(tmp_path)) == "done" for r in runs)
    saved = json.loads((runs[1].folder(tmp_path) / "config.json").read_text())
    assert saved["config"]["seed"] == 1 and saved["config"]["threads"] == 1


def test_a_two_run_grid_on_the_local_pool(tiny, tmp_path):  # noqa: F811
    _two_act_runs(tiny, tmp_path, workers=2)


def test_a_grid_on_a_local_ray_cluster_gives_the_pool_results(tiny, tmp_path):  # noqa: F811
    """Two tiny Res-HIL runs through Ray (``--ray local``: a cluster started for them) and
    through the process pool: the same metrics, wall clock aside (the dev extra installs
    ray, so this runs in CI)."""
    import ray  # noqa: F401  (the ray extra; a missing one fails here, it is not skipped)

    runs = [paper_tables.Run("peg_in_hole_easy", "res_hil", seed) for seed in (0, 1)]
    metrics = {}
    for engine, kwargs in (("pool", {}), ("ray", {"ray_address": "local"})):
        results = paper_tables.run_grid(runs, tmp_path / engine, tiny, workers=2,
                                        progress=False, **kwargs)
        assert [results[r]["returncode"] for r in runs] == [0, 0], [
            r.log(tmp_path / engine).read_text() for r in runs]
        metrics[engine] = [[{name: value for name, value in row.items() if name != "wall_s"}
                            for row in RunFolder(r.folder(tmp_path / engine)).read_metrics()]
                           for r in runs]
    assert metrics["ray"] == metrics["pool"]
    assert all(len(rows) == 3 for rows in metrics["pool"])


def test_async_learning_compares_matching_evaluation_points(tmp_path):
    async_learning = load_benchmark("async_learning")
    for kind, successes in (("sync", [0.0, 0.2, 0.6]), ("async", [0.0, 0.4, 0.9])):
        for seed in (0, 1):
            folder = RunFolder(tmp_path / kind / f"seed-{seed}")
            folder.path.mkdir(parents=True)
            folder.write_metrics([{"transitions": 840 * i, "updates": 3360 * i,
                                   "success_rate": s + 0.1 * seed}
                                  for i, s in enumerate(successes)])
    table = async_learning.compare([0, 1], tmp_path / "async", tmp_path / "sync")
    assert "| 1 | 840 | 3360 / 3360 | 30% | 50% |" in table
    assert "| 840 (2) | 2 | 25% | 45% |" in table  # medians of 20/30 and 40/50
    assert "| 1680 (4) | 2 | 65% | 95% |" in table


def test_tables_only_rebuilds_tables_and_figures_and_a_copy_of_the_figures(tmp_path, capsys):
    easy = "peg_in_hole_easy"
    _fixture_run(tmp_path, easy, "res_hil", 0, [0.5] * 11)
    assert paper_tables.main(["--grid", "methods", "--tasks", easy, "--out", str(tmp_path),
                              "--tables-only", "--figures", str(tmp_path / "docs")]) == 0
    tables = (tmp_path / "tables-methods.md").read_text()
    assert tables.startswith("Observations: state. Budgets (simulated minutes): "
                             "peg_in_hole_easy 20.")
    assert "| Res-HIL | 50 (s0 50) [paper 100] |" in tables  # after 10 minutes
    for folder in (tmp_path / "figures" / "methods", tmp_path / "docs"):
        assert (folder / f"{easy}-success_rate.png").is_file()
    assert "figure: " + str(tmp_path / "docs" / f"{easy}-success_rate.png") in \
        capsys.readouterr().out


def test_pixel_runs_name_their_encoder_by_fingerprint_recorded_or_not(tmp_path,
                                                                      tiny_encoder):
    """A run whose config.json records the encoder's fingerprint and an older one that
    names only its weights file group as one mode when they used the same weights."""
    import dataclasses

    from reshil.encoder import load_encoder

    fingerprint = load_encoder(tiny_encoder).fingerprint()
    config = TrainConfig(task="peg_in_hole_easy", obs="pixels")
    config = dataclasses.replace(config, encoder=dataclasses.replace(
        config.encoder, weights=str(tiny_encoder)))
    for seed, facts in enumerate([{"observation": {"obs": "pixels", "image_size": 84,
                                                   "encoder": fingerprint}}, {}]):
        folder = RunFolder(paper_tables.Run("peg_in_hole_easy", "res_hil", seed
                                            ).folder(tmp_path))
        folder.write_config("res_hil", dataclasses.replace(config, seed=seed), facts)
        folder.write_metrics([{"transitions": 840 * i, "success_rate": 0.5}
                              for i in range(11)])
    assert paper_tables.observation_modes(tmp_path, ["peg_in_hole_easy"], ["res_hil"],
                                          [0, 1]) == f"pixels (84 px, encoder {fingerprint})"


def test_pixel_runs_from_two_checkouts_name_the_same_committed_encoder(tmp_path):
    import dataclasses

    for seed, root in enumerate(["/work/a", "/work/b"]):
        run = paper_tables.Run("peg_in_hole_easy", "res_hil", seed)
        folder = RunFolder(run.folder(tmp_path))
        config = TrainConfig(task="peg_in_hole_easy", seed=seed, obs="pixels")
        config = dataclasses.replace(config, encoder=dataclasses.replace(
            config.encoder, weights=f"{root}/results/encoders/E/encoder.pt"))
        folder.write_config("res_hil", config, {})
        folder.write_metrics([{"transitions": 840 * i, "success_rate": 0.5}
                              for i in range(11)])
    own = RunFolder(paper_tables.Run("peg_in_hole_easy", "act", 0).folder(tmp_path))
    own.write_config("act", dataclasses.replace(config, encoder=dataclasses.replace(
        config.encoder, weights="/home/me/results/resnet18.pth")), {})
    own.write_metrics([{"transitions": 840 * i, "success_rate": 0.5} for i in range(11)])
    assert paper_tables.observation_modes(tmp_path, ["peg_in_hole_easy"], ["res_hil", "act"],
                                          [0, 1]) == (
        "pixels (84 px, encoder /home/me/results/resnet18.pth), "
        "pixels (84 px, encoder results/encoders/E/encoder.pt)")


def test_a_kept_folder_s_manifest_holds_the_union_of_its_grid_processes(tmp_path):
    results = tmp_path / "results" / "grid"
    paper_tables.write_manifest(results, "methods", ["peg_in_hole_hard"], ["res_hil"], [2],
                                "docs/images/curves")
    paper_tables.write_manifest(results, "methods", ["peg_in_hole_easy"], ["act", "res_hil"],
                                [0], None)
    manifest = paper_tables.read_manifest(results / paper_tables.MANIFEST)
    assert manifest == {"grid": "methods", "tasks": ["peg_in_hole_easy", "peg_in_hole_hard"],
                        "methods": ["act", "res_hil"], "seeds": [0, 2],
                        "figures": "docs/images/curves"}
    with pytest.raises(ValueError, match="holds the methods grid's runs, not ablation's"):
        paper_tables.write_manifest(results, "ablation", ["peg_in_hole_easy"], ["res_hil"],
                                    [0], None)


def test_rebuild_gives_every_kept_grid_the_tables_tables_only_gives(tmp_path):
    easy, root = "peg_in_hole_easy", tmp_path / "results"
    methods, ablation = root / "methods", root / "ablation"
    _fixture_run(methods, easy, "res_hil", 0, [0.5] * 11)
    _fixture_run(ablation, easy, "res_hil_no_bc", 1, [0.25] * 16, budget_minutes=30.0)
    paper_tables.write_manifest(methods, "methods", [easy], paper_tables.GRIDS["methods"],
                                [0, 1, 2], "docs/curves")
    paper_tables.write_manifest(ablation, "ablation", [easy], paper_tables.GRIDS["ablation"],
                                [0, 1, 2], None)
    assert paper_tables.main(["--rebuild", str(root)]) == 0
    rebuilt = (methods / "tables-methods.md").read_text()
    assert "| Res-HIL | 50 (s0 50) [paper 100] |" in rebuilt
    assert (tmp_path / "docs" / "curves" / f"{easy}-success_rate.png").is_file()
    assert "w/o BC" in (ablation / "tables-ablation.md").read_text()
    assert paper_tables.main(["--grid", "methods", "--tasks", easy, "--out", str(methods),
                              "--tables-only"]) == 0
    assert (methods / "tables-methods.md").read_text() == rebuilt


def test_rebuild_names_a_broken_manifest_and_an_empty_root(tmp_path):
    with pytest.raises(FileNotFoundError, match="no grid.json under"):
        paper_tables.rebuild(tmp_path)
    (tmp_path / "grid").mkdir()
    (tmp_path / "grid" / paper_tables.MANIFEST).write_text('{"grid": "methods"}')
    with pytest.raises(ValueError, match=r"grid\.json: not a grid manifest"):
        paper_tables.rebuild(tmp_path)
    (tmp_path / "grid" / paper_tables.MANIFEST).write_text(
        '{"grid": "methods", "tasks": ["peg_in_hole_medium"], "methods": ["act"], "seeds": [0]}')
    with pytest.raises(ValueError, match="unknown grid or tasks"):
        paper_tables.rebuild(tmp_path)


def test_a_grid_with_keep_writes_the_manifest_rebuild_reads(tmp_path, monkeypatch):
    easy, results = "peg_in_hole_easy", tmp_path / "results" / "kept"

    def execute(argv, log):  # "trains" the run
        _fixture_run(tmp_path / "runs", easy, "res_hil", 1, [0.5] * 11)
        return {"returncode": 0, "wall_s": 0}

    monkeypatch.setattr(paper_tables, "execute", execute)
    assert paper_tables.main(["--grid", "methods", "--tasks", easy, "--methods", "res_hil",
                              "--seeds", "1", "--out", str(tmp_path / "runs"), "--keep",
                              str(results), "--workers", "1", "--quiet"]) == 0
    assert paper_tables.read_manifest(results / paper_tables.MANIFEST) == {
        "grid": "methods", "tasks": [easy], "methods": ["res_hil"], "seeds": [1]}
    kept = (results / "tables-methods.md").read_text()
    assert paper_tables.main(["--rebuild", str(tmp_path / "results")]) == 0
    assert (results / "tables-methods.md").read_text() == kept
