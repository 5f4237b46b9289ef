"""The experiment sweep (fvla_drake.experiments): its plan follows the paper's tables, skips what
is finished, reuses ForceVLA2's run for rows that are the same model, and its report tabulates
evaluation summaries (with the routing weights) without inventing rows."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
from pathlib import Path

import pytest

from fvla_drake.experiments import EXPERIMENTS, ExperimentError, Sweep, main
from fvla_drake.eval import TASK_COLUMNS
from fvla_drake.policy.configuration import make_config


def sweep(tmp_path: Path, **kw) -> Sweep:
    return Sweep(data=tmp_path / "ds", runs=tmp_path / "runs", results=tmp_path / "results",
                 python="python", **kw)


def fake_summary(out: Path, tasks: list[str], rate: float, trials: int = 20, routing=None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    per_task = {t: {"trials": trials, "successes": int(rate * trials), "success_rate": rate,
                    "failures": {"overload": trials - int(rate * trials)}} for t in tasks}
    (out / "summary.json").write_text(json.dumps({
        "per_task": per_task, "average_success_rate": rate, "trials_per_task": trials,
        "overload_failures": sum(v["failures"]["overload"] for v in per_task.values())}))
    if routing:
        (out / "episodes.jsonl").write_text("".join(
            json.dumps({"task": t, "details": {"routing": r}}) + "\n" for t, r in routing))


def test_rows_that_equal_forcevla2_are_the_same_model():
    full = make_config("forcevla2")
    for v in ("fp_me_cm", "moe_vm_fm", "inject_state_fusion"):
        other = make_config(v)
        assert {k: x for k, x in vars(other).items() if k != "variant"} == \
               {k: x for k, x in vars(full).items() if k != "variant"}, v


def test_plan_trains_forcevla2_and_pi0_first_and_each_run_once(tmp_path):
    s = sweep(tmp_path, main_steps=300, ablation_steps=100)
    plan = s.plan(list(EXPERIMENTS))
    trains = [c for _, c in plan if "fvla_drake.train" in c]
    outs = [c[c.index("--out") + 1] for c in trains]
    assert len(outs) == len(set(outs))
    assert Path(outs[0]).name == "forcevla2-300" and Path(outs[1]).name == "pi0-300"
    assert all(c[c.index("--steps") + 1] == Path(o).name.rsplit("-", 1)[1] for c, o in zip(trains, outs))
    # the ablation rows equal to forcevla2 evaluate forcevla2's ablation-budget run
    evals = {c[c.index("--out") + 1]: c for _, c in plan if "fvla_drake.eval" in c}
    for row in ("fp_me_cm/eval/fp_me_cm", "moe_input/eval/moe_vm_fm", "injection/eval/inject_state_fusion"):
        cmd = evals[str(tmp_path / "results" / row)]
        assert cmd[cmd.index("--policy") + 1] == str(tmp_path / "runs/forcevla2-100/final")
    # each evaluation comes after the training it needs
    index = {tuple(c): i for i, (_, c) in enumerate(plan)}
    for _, c in plan:
        if "fvla_drake.eval" in c:
            run = str(Path(c[c.index("--policy") + 1]).parent)
            tr = [i for t, i in index.items() if "fvla_drake.train" in t and t[t.index("--out") + 1] == run]
            assert all(i < index[tuple(c)] for i in tr)


def test_runs_with_a_transition_head_are_calibrated_between_training_and_evaluation(tmp_path):
    s = sweep(tmp_path, main_steps=300)
    plan = [c for _, c in s.plan(["main_table"])]
    cal = [c for c in plan if "fvla_drake.calibrate" in c]
    # of the main table only ForceVLA2 predicts s_t
    assert [c[3] for c in cal] == [str(tmp_path / "runs/forcevla2-300/final")] and "--write" in cal[0]
    i = plan.index(cal[0])
    assert "fvla_drake.train" in plan[i - 1] and "fvla_drake.eval" in plan[i + 1]
    assert "forcevla2-300" in plan[i + 1][plan[i + 1].index("--policy") + 1]
    with pytest.raises(ExperimentError, match="--dev-data"):
        (tmp_path / "runs/forcevla2-300/final").mkdir(parents=True)
        s.run(["main_table"])
    (tmp_path / "runs/forcevla2-300/final/execution.json").write_text('{"execution": {}}')
    assert not any("fvla_drake.calibrate" in c for _, c in s.plan(["main_table"]))


def test_finished_pieces_are_skipped_and_interrupted_runs_resume(tmp_path):
    s = sweep(tmp_path, main_steps=300)
    (tmp_path / "runs/forcevla2-300/final").mkdir(parents=True)
    (tmp_path / "runs/forcevla2-300/final/execution.json").write_text('{"execution": {}}')   # calibrated
    (tmp_path / "runs/pi0-300/checkpoints").mkdir(parents=True)
    (tmp_path / "runs/pi0-300/checkpoints/last").symlink_to(".")
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", ["press_bottle"], 1.0)
    plan = [c for _, c in s.plan(["main_table"])]
    assert not any("forcevla2-300" in " ".join(c) for c in plan if "fvla_drake.traces" not in c)
    pi0 = next(c for c in plan if "fvla_drake.train" in c)
    assert pi0[pi0.index("--out") + 1].endswith("pi0-300") and "--resume" in pi0
    # a summary with other trials than asked is not finished
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", ["press_bottle"], 1.0, trials=5)
    assert any("--out" in c and c[c.index("--out") + 1].endswith("eval/forcevla2") for _, c in s.plan(["main_table"]))


def test_report_tabulates_rows_and_routing(tmp_path):
    s = sweep(tmp_path)
    tasks = ["press_bottle", "clean_board"]
    free = {"frames_free": 10, "frames_in_contact": 30, "visual_free": 0.6, "state_free": 0.3,
            "force_free": 0.1, "visual_contact": 0.2, "state_contact": 0.3, "force_contact": 0.5}
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", tasks, 0.9,
                 routing=[("press_bottle", free), ("clean_board", free)])
    fake_summary(tmp_path / "results/main_table/eval/pi0", tasks, 0.25)
    out = s.report(["main_table"])["main_table"]
    assert set(out["rows"]) == {"forcevla2", "pi0"}
    table = (tmp_path / "results/main_table/table.md").read_text()
    assert "| ForceVLA2 | 90.0 [70–97] | 90.0 [70–97] | 90.0 [77–96] | 4 | 66.0 |" in table
    assert "| π0 | 25.0 [11–47] | 25.0 [11–47] | 25.0 [14–40] | 30 | 18.0 |" in table
    assert out["routing"]["all"]["force_contact"] == 0.5 and out["routing"]["all"]["frames_in_contact"] == 60
    assert "| Method | overload | total |" in table and "| ForceVLA2 | 4 | 4 |" in table and "| π0 | 30 | 30 |" in table
    assert (tmp_path / "results/main_table/success.png").read_bytes()[:4] == b"\x89PNG"
    assert s.report(["injection"]) == {}  # nothing evaluated: no table


def test_routing_per_token_group_from_a_trace():
    from fvla_drake.tasks.runner import routing_summary

    # t, |f|, w_V, w_S, w_F, then [visual, text, state, force tokens] x [V, S, F experts]
    free = [0.1, 0.0, 0.6, 0.3, 0.1] + [0.9, 0.1, 0.0, 0.8, 0.2, 0.0, 0.0, 0.7, 0.3, 0.0, 0.0, 0.6]
    touch = [0.2, 9.0, 0.5, 0.3, 0.2] + [0.8, 0.1, 0.1, 0.8, 0.2, 0.0, 0.0, 0.4, 0.6, 0.0, 0.0, 0.9]
    old = routing_summary(np.array([free[:5], touch[:5]]))               # older traces: no groups
    assert "groups" not in old and old["force_contact"] == 0.2
    r = routing_summary(np.array([free, free, touch]))
    assert r["frames_free"] == 2 and r["frames_in_contact"] == 1
    assert r["groups"]["force"]["force_free"] == 0.6 and r["groups"]["force"]["force_contact"] == 0.9
    assert r["groups"]["state"]["force_contact"] == 0.6 and r["groups"]["visual"]["visual_free"] == 0.9
    nan_force = free[:14] + [np.nan] * 3                                 # a model without E_F
    assert routing_summary(np.array([nan_force]))["groups"]["force"]["force_free"] is None


def test_report_tabulates_routing_per_token_group(tmp_path):
    s = sweep(tmp_path)
    grp = {"visual_free": 0.9, "visual_contact": 0.7, "state_free": 0.1, "state_contact": 0.1,
           "force_free": 0.0, "force_contact": 0.2}
    r = {"frames_free": 10, "frames_in_contact": 30, "visual_free": 0.6, "state_free": 0.3, "force_free": 0.1,
         "visual_contact": 0.2, "state_contact": 0.3, "force_contact": 0.5,
         "groups": {"visual": grp, "force": {**grp, "force_free": 0.4, "force_contact": 0.8}}}
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", ["press_bottle"], 0.9,
                 routing=[("press_bottle", r)])
    fake_summary(tmp_path / "results/main_table/eval/pi0", ["press_bottle"], 0.25)
    out = s.report(["main_table"])["main_table"]
    assert out["routing"]["all"]["groups"]["force"]["force_contact"] == 0.8
    table = (tmp_path / "results/main_table/table.md").read_text()
    assert "| force | 0.900 → 0.700 | 0.100 → 0.100 | 0.400 → 0.800 |" in table


def test_report_copies_each_evaluated_runs_configs_into_results(tmp_path):
    s = sweep(tmp_path)
    run = tmp_path / "runs/forcevla2-30000"
    (run / "final").mkdir(parents=True)
    (run / "config.json").write_text('{"train": {"steps": 30000}}')
    (run / "final/config.json").write_text('{"variant": "forcevla2"}')
    (run / "final/execution.json").write_text('{"execution": {"transition_threshold": 0.9}}')
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", ["press_bottle"], 0.9)
    fake_summary(tmp_path / "results/main_table/eval/pi0", ["press_bottle"], 0.2)  # its run is not here
    s.report(["main_table"])
    dest = tmp_path / "results/main_table/configs"
    assert sorted(p.name for p in dest.iterdir()) == ["forcevla2-30000"]
    assert sorted(p.name for p in (dest / "forcevla2-30000").iterdir()) == ["execution.json", "policy.json", "train.json"]
    assert json.loads((dest / "forcevla2-30000/train.json").read_text())["train"]["steps"] == 30000
    # FP + ME + CM is forcevla2's run (the sweep's ablation budget defaults to 30k): its folder; the
    # other rows' runs are not here
    assert [p.name for p in s.copy_configs(EXPERIMENTS["fp_me_cm"], list(EXPERIMENTS["fp_me_cm"].evaluations))] \
        == ["forcevla2-30000"]


def test_cli_errors_exit_2(tmp_path, capsys):
    assert main(["plan", "--only", "main_table,nope"]) == 2
    assert "unknown experiment(s) nope" in capsys.readouterr().err
    assert main(["run", "--data", str(tmp_path), "--results", str(tmp_path)]) == 2
    assert "not a dataset" in capsys.readouterr().err
    assert main(["plan", "--trials", "0"]) == 2
    assert main(["plan", "--variants", "forcevla2,pi1"]) == 2
    assert "unknown variant(s) pi1" in capsys.readouterr().err


def test_variants_restrict_the_rows_and_the_short_main_table_shares_the_ablation_runs(tmp_path):
    s = sweep(tmp_path, main_steps=300, ablation_steps=100, variants=("forcevla2", "pi0"))
    plan = [c for _, c in s.plan(["main_table", "main_table_short", "fp_me_cm"])]
    outs = [c[c.index("--out") + 1] for c in plan if "fvla_drake.train" in c]
    assert sorted(Path(o).name for o in outs) == ["forcevla2-100", "forcevla2-300", "pi0-100", "pi0-300"]
    evals = [c[c.index("--out") + 1] for c in plan if "fvla_drake.eval" in c]
    assert str(tmp_path / "results/main_table_short/eval/pi0") in evals
    assert not any("pi05" in e for e in evals)
    # the short main table carries the paper's real-robot column too
    fake_summary(tmp_path / "results/main_table_short/eval/forcevla2", ["press_bottle"], 0.5)
    s.report(["main_table_short"])
    assert "paper (real robot) Avg." in (tmp_path / "results/main_table_short/table.md").read_text()


def test_traces_follow_pi0_and_are_skipped_once_complete(tmp_path):
    from fvla_drake.traces import TASKS
    s = sweep(tmp_path, main_steps=300)
    plan = [c for _, c in s.plan(["main_table"])]
    i_tr = next(i for i, c in enumerate(plan) if "fvla_drake.traces" in c)
    i_pi0_eval = next(i for i, c in enumerate(plan) if "fvla_drake.eval" in c and c[c.index("--out") + 1].endswith("eval/pi0"))
    i_pi05 = next(i for i, c in enumerate(plan) if "fvla_drake.train" in c and c[c.index("--out") + 1].endswith("pi05-300"))
    assert i_pi0_eval < i_tr < i_pi05
    cmd = plan[i_tr]
    assert cmd.count("--policy") == 2 and cmd[cmd.index("--policy") + 1].endswith("runs/forcevla2-300/final")
    out = tmp_path / "results/main_table/traces"
    out.mkdir(parents=True)
    (out / "traces.json").write_text(json.dumps({"tasks": {t: {} for t in TASKS[:2]}}))
    assert any("fvla_drake.traces" in c for _, c in s.plan(["main_table"]))
    (out / "traces.json").write_text(json.dumps({"tasks": {t: {} for t in TASKS}}))
    assert not any("fvla_drake.traces" in c for _, c in s.plan(["main_table"]))


def test_report_writes_the_readme_block_and_the_margin_over_pi0(tmp_path, capsys):
    from fvla_drake.experiments import README_BEGIN, README_END
    tasks = ["press_bottle", "clean_board"]
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", tasks, 0.9)
    fake_summary(tmp_path / "results/main_table/eval/pi0", tasks, 0.25)
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n{README_BEGIN}\nold text\n{README_END}\nafter\n")
    assert main(["report", "--only", "main_table", "--results", str(tmp_path / "results"),
                 "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore\n") and text.endswith(f"{README_END}\nafter\n")
    assert "old text" not in text
    assert "| ForceVLA2 | 90.0 [70–97] (80.0) | - (75.0) | 90.0 [70–97] (70.0) | - (35.0) | - (70.0) | 90.0 [77–96] | 66.0 | 4 |" in text
    assert "| π0 | 25.0 [11–47] (35.0) |" in text and "Press bottle +65.0" in text and "Avg. +65.0" in text
    summary = json.loads((tmp_path / "results/main_table/summary.json").read_text())
    assert summary["margin_over_pi0"] == {"press_bottle": 65.0, "clean_board": 65.0, "avg": 65.0}
    # a README without the markers is left alone
    plain = tmp_path / "PLAIN.md"
    plain.write_text("# nothing to fill\n")
    assert main(["report", "--only", "main_table", "--results", str(tmp_path / "results"),
                 "--readme", str(plain)]) == 0
    assert plain.read_text() == "# nothing to fill\n"


def test_failure_table_sums_classes_over_tasks_most_common_first():
    from fvla_drake.experiments import Evaluation, failure_table
    a = {"per_task": {"press_bottle": {"failures": {"overload": 1, "timeout": 2}},
                      "clean_board": {"failures": {"markers_left": 5}}}}
    b = {"per_task": {"press_bottle": {"failures": {}}, "clean_board": {"failures": {"timeout": 1}}}}
    lines = failure_table([(Evaluation("forcevla2", "forcevla2"), a), (Evaluation("pi0", "pi0"), b)])
    assert "| Method | markers_left | timeout | overload | total |" in lines
    assert "| ForceVLA2 | 5 | 2 | 1 | 8 |" in lines and "| π0 | 0 | 1 | 0 | 1 |" in lines
    assert failure_table([(Evaluation("pi0", "pi0"), b | {"per_task": {}})]) == []


def test_failure_lines_per_task_name_each_methods_classes_most_common_first():
    from fvla_drake.experiments import Evaluation, failure_by_task_lines
    a = {"per_task": {"press_bottle": {"failures": {"overload": 1, "timeout": 2}},
                      "clean_board": {"failures": {}}}}
    b = {"per_task": {"press_bottle": {"failures": {"timeout": 0}}}}
    lines = failure_by_task_lines([(Evaluation("forcevla2", "forcevla2"), a), (Evaluation("pi0", "pi0"), b)],
                                  ["press_bottle", "clean_board"])
    assert "| Task | ForceVLA2 | π0 |" in lines
    assert "| Press bottle | timeout 2, overload 1 | - |" in lines
    assert "| Clean board | - |  |" in lines


def test_report_refuses_an_evaluation_of_another_run_than_its_settings_name(tmp_path, capsys):
    out = tmp_path / "results/main_table_short/eval/forcevla2"
    fake_summary(out, ["press_bottle"], 0.5)
    summary = json.loads((out / "summary.json").read_text())
    (out / "summary.json").write_text(json.dumps(summary | {"policy": "runs/forcevla2-100/final"}))
    args = ["report", "--only", "main_table_short", "--results", str(tmp_path / "results"),
            "--runs", str(tmp_path / "runs"), "--readme", str(tmp_path / "R.md")]
    assert main(args) == 2                                    # the default --ablation-steps: 30000
    err = capsys.readouterr().err
    assert "evaluated runs/forcevla2-100/final" in err and "--ablation-steps 30000" in err
    assert not (tmp_path / "results/main_table_short/table.md").exists()
    assert main(args + ["--ablation-steps", "100"]) == 0
    assert "100 training steps" in (tmp_path / "results/main_table_short/table.md").read_text()
    # a row evaluated from the run's kept float16 copy is the same run
    (out / "summary.json").write_text(json.dumps(summary | {"policy": "results/checkpoints/v2/forcevla2-100"}))
    assert main(args + ["--ablation-steps", "100"]) == 0


def test_corrective_data_is_generated_first_then_trained_on_in_its_own_runs(tmp_path):
    s = sweep(tmp_path, main_steps=300, corrective_data=tmp_path / "dart")
    plan = [c for _, c in s.plan(["corrective_data"])]
    gen = plan[0]
    assert "fvla_drake.data.generate" in gen and gen[gen.index("--out") + 1] == str(tmp_path / "dart")
    assert float(gen[gen.index("--action-noise") + 1]) > 0 and "--resume" not in gen
    assert gen[gen.index("--episodes-per-task") + 1] == "200" and gen[gen.index("--seed") + 1] == "0"
    trains = [c for c in plan if "fvla_drake.train" in c]
    assert [Path(c[c.index("--out") + 1]).name for c in trains] == ["forcevla2-dart-300", "pi0-dart-300"]
    assert all(c[c.index("--data") + 1] == str(tmp_path / "dart") for c in trains)
    evals = [c for c in plan if "fvla_drake.eval" in c]
    assert evals[0][evals[0].index("--policy") + 1] == str(tmp_path / "runs/forcevla2-dart-300/final")
    # an interrupted generation resumes; a complete one (its generation log) is skipped
    (tmp_path / "dart" / "meta").mkdir(parents=True)
    assert "--resume" in s.plan(["corrective_data"])[0][1]
    (tmp_path / "dart" / "meta" / "generation_log.jsonl").write_text("{}\n")
    assert not any("fvla_drake.data.generate" in c for _, c in s.plan(["corrective_data"]))
    # the reference tables never train on it
    assert all("dart" not in " ".join(c) for _, c in s.plan(["main_table", "robustness"]))


def test_run_reports_each_experiment_as_soon_as_an_evaluation_finishes(tmp_path, monkeypatch):
    import fvla_drake.experiments as ex
    begin, end = ex.readme_markers("main_table_short")
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{begin}\nold\n{end}\n")
    s = sweep(tmp_path, ablation_steps=100, variants=("forcevla2", "pi0"), dev_data=tmp_path / "dev",
              readme=readme)
    table = tmp_path / "results/main_table_short/table.md"
    seen = []

    def fake_call(cmd):
        seen.append((cmd[2], table.is_file() and table.read_text(), readme.read_text()))
        out = Path(cmd[cmd.index("--out") + 1]) if "--out" in cmd else None
        if cmd[2] == "fvla_drake.train":
            (out / "final").mkdir(parents=True)
        elif cmd[2] == "fvla_drake.calibrate":
            (Path(cmd[3]) / "execution.json").write_text('{"execution": {}}')
        elif cmd[2] == "fvla_drake.eval":
            fake_summary(out, ["press_bottle"], 0.5 if "forcevla2" in str(out) else 0.1)
        return 0

    monkeypatch.setattr(ex.subprocess, "call", fake_call)
    s.run(["main_table_short"])
    assert [c for c, _, _ in seen] == ["fvla_drake.train", "fvla_drake.calibrate", "fvla_drake.eval",
                                    "fvla_drake.train", "fvla_drake.eval"]
    # pi0's training started with ForceVLA2's row already in the table; pi0's row was added after its eval
    assert seen[3][1] and "| ForceVLA2 | 50.0 [" in seen[3][1] and "π0" not in seen[3][1]
    assert "| π0 | 10.0 [" in table.read_text()
    # and so did the README's block of the table, between its markers only
    assert "| ForceVLA2 | 50.0 [30–70] (80.0) |" in seen[3][2] and "old" not in seen[3][2]
    assert "| π0 | 10.0 [3–30] (35.0) |" in readme.read_text() and readme.read_text().startswith("intro\n")
    assert (tmp_path / "results/main_table_short/configs/forcevla2-100").is_dir()


def test_rows_of_one_task_each_get_no_average_column(tmp_path):
    s = sweep(tmp_path)
    fake_summary(tmp_path / "results/robustness/eval/forcevla2-base_drop", ["press_bottle"], 0.9)
    fake_summary(tmp_path / "results/robustness/eval/forcevla2-vase_rotate", ["clean_vase"], 0.05)
    s.report(["robustness"])
    table = (tmp_path / "results/robustness/table.md").read_text()
    assert "| Method | Press bottle | Clean vase | overload |" in table
    assert "| ForceVLA2 (base_drop) | 90.0 [70–97] | - | 2 |" in table
    assert "Avg." not in table


def test_report_fills_only_the_readme_block_of_its_benchmark_version(tmp_path):
    from fvla_drake.experiments import readme_markers
    out = tmp_path / "results/main_table/eval/forcevla2"
    fake_summary(out, ["press_bottle"], 0.9)
    summary = json.loads((out / "summary.json").read_text())
    (b1, e1), (b2, e2) = readme_markers("main_table", 1), readme_markers("main_table", 2)
    readme = tmp_path / "README.md"
    readme.write_text(f"{b1}\nthe v1 table\n{e1}\nbetween\n{b2}\nold\n{e2}\n")
    args = ["report", "--only", "main_table", "--results", str(tmp_path / "results"), "--readme", str(readme)]
    (out / "summary.json").write_text(json.dumps(summary | {"benchmark_version": 2}))
    assert main(args) == 0
    text = readme.read_text()
    assert "the v1 table" in text and "old" not in text
    assert "benchmark v2" in text.split(b2)[1] and "| ForceVLA2 | 90.0 [70–97] (80.0) |" in text.split(b2)[1]
    # the table's link is relative to the README that shows it (the repository's root, or the
    # results folder's own README)
    assert f"]({os.path.relpath(tmp_path / 'results/main_table', tmp_path)}/table.md)" in text.split(b2)[1]
    inner = tmp_path / "results/README.md"
    inner.write_text(f"{b2}\n{e2}\n")
    assert main([*args[:-1], str(inner)]) == 0
    assert "[`" in inner.read_text() and "](main_table/table.md)" in inner.read_text()
    # a version the README has no block for leaves it untouched
    (out / "summary.json").write_text(json.dumps(summary | {"benchmark_version": 3}))
    before = readme.read_text()
    assert main(args) == 0 and readme.read_text() == before


def test_report_fills_the_readme_block_of_each_main_table_with_its_own_rows(tmp_path):
    from fvla_drake.experiments import readme_markers
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", ["press_bottle"], 0.9)
    fake_summary(tmp_path / "results/main_table_short/eval/forcevla2", ["press_bottle"], 0.6)
    fake_summary(tmp_path / "results/main_table_short/eval/acp", ["press_bottle"], 0.3)
    (b1, e1), (b2, e2) = readme_markers("main_table"), readme_markers("main_table_short")
    readme = tmp_path / "README.md"
    readme.write_text(f"{b1}\nold\n{e1}\nbetween\n{b2}\nold\n{e2}\n")
    assert main(["report", "--only", "main_table,main_table_short", "--results", str(tmp_path / "results"),
                 "--ablation-steps", "10000", "--readme", str(readme)]) == 0
    text = readme.read_text()
    full = text.split(b1)[1].split(e1)[0]
    short = text.split(b2)[1].split(e2)[0]
    assert "| ForceVLA2 | 90.0 [70–97] (80.0) |" in full and "ACP" not in full and "30000 training steps" in full
    assert "| ForceVLA2 | 60.0 [39–78] (80.0) |" in short and "| ACP | 30.0 [15–52] (25.0) |" in short
    assert "10000 training steps" in short and "\nbetween\n" in text and "old" not in text


def test_generate_data_makes_missing_datasets_first_and_only_when_asked(tmp_path, capsys):
    dev = tmp_path / "dev"
    s = sweep(tmp_path, main_steps=300, dev_data=dev, generate_data=True)
    plan = [c for _, c in s.plan(["main_table"])]
    gens = plan[:2]
    assert all("fvla_drake.data.generate" in c for c in gens)
    assert [c[c.index("--out") + 1] for c in gens] == [str(tmp_path / "ds"), str(dev)]
    assert [c[c.index("--episodes-per-task") + 1] for c in gens] == ["200", "10"]
    assert [c[c.index("--seed") + 1] for c in gens] == ["0", "500000"]
    assert not any("--resume" in c for c in gens)
    # benchmark v2: the training set is half corrective, the development set clean
    ref, dev_cmd = gens
    assert ref[ref.index("--action-noise") + 1] == "0.012" and ref[ref.index("--corrective-share") + 1] == "0.5"
    assert "--action-noise" not in dev_cmd
    assert "fvla_drake.train" in plan[2]
    # an interrupted generation resumes; a complete one is skipped
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    assert "--resume" in s.plan(["main_table"])[0][1]
    (tmp_path / "ds" / "meta" / "generation_log.jsonl").write_text("{}\n")
    (dev / "meta").mkdir(parents=True)
    (dev / "meta" / "generation_log.jsonl").write_text("{}\n")
    assert not any("fvla_drake.data.generate" in c for _, c in s.plan(["main_table"]))
    # without the flag nothing is generated, and a missing dataset is an error that says what to do
    s.generate_data = False
    (tmp_path / "ds" / "meta" / "generation_log.jsonl").unlink()
    assert not any("fvla_drake.data.generate" in c for _, c in s.plan(["main_table"]))
    assert main(["plan", "--data", str(tmp_path / "missing")]) == 2
    assert "--generate-data" in capsys.readouterr().err
    # with it, a folder that is neither a dataset nor an interrupted generation is refused
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main(["plan", "--data", str(other), "--generate-data"]) == 2
    assert "will not write into it" in capsys.readouterr().err
    assert main(["plan", "--data", str(tmp_path / "missing"), "--generate-data", "--runs", str(tmp_path / "runs"),
                 "--results", str(tmp_path / "results"), "--only", "main_table"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("[main_table] python -m fvla_drake.data.generate")


def test_finished_rows_are_not_retrained_where_runs_are_gone(tmp_path):
    """A machine that lost runs/ but has the committed results must not retrain finished rows:
    only the rows still to evaluate are trained."""
    s = sweep(tmp_path, ablation_steps=100)
    for v in ("forcevla2", "pi0"):
        fake_summary(tmp_path / "results/main_table_short/eval" / v, list(TASK_COLUMNS), 0.5)
    plan = [c for _, c in s.plan(["main_table_short"])]
    trained = [Path(c[c.index("--out") + 1]).name for c in plan if "fvla_drake.train" in c]
    assert trained == ["pi05-100", "acp-100", "pi0_f-100", "forcevla-100"]
    assert not any("fvla_drake.calibrate" in c for c in plan)
    # the ablation table still needs forcevla2's and pi0's runs (its own rows), and trains each once
    plan = [c for _, c in s.plan(["main_table_short", "fp_me_cm"])]
    trained = [Path(c[c.index("--out") + 1]).name for c in plan if "fvla_drake.train" in c]
    assert trained.count("forcevla2-100") == 1 and trained.count("pi0-100") == 1
    # the traces need both main-budget runs even when both main rows are evaluated
    s = sweep(tmp_path, main_steps=300)
    for v in ("pi0", "pi05", "acp", "pi0_f", "forcevla", "forcevla2"):
        fake_summary(tmp_path / "results/main_table/eval" / v, list(TASK_COLUMNS), 0.5)
    plan = [c for _, c in s.plan(["main_table"])]
    assert [Path(c[c.index("--out") + 1]).name for c in plan if "fvla_drake.train" in c] == \
        ["forcevla2-300", "pi0-300"]
    assert "fvla_drake.traces" in plan[-1]


def test_variants_that_reuse_the_forcevla2_run_come_from_the_variant_table():
    from fvla_drake.experiments import SAME_AS_FORCEVLA2
    from fvla_drake.policy.configuration import VARIANTS, make_config, same_network_as

    def network(v):
        return {k: x for k, x in make_config(v).to_dict().items() if k != "variant"}

    assert SAME_AS_FORCEVLA2 == same_network_as("forcevla2")
    assert set(SAME_AS_FORCEVLA2) == {v for v in VARIANTS if v != "forcevla2" and network(v) == network("forcevla2")}
    assert SAME_AS_FORCEVLA2 == ("fp_me_cm", "moe_vm_fm", "inject_state_fusion")     # the paper's "= full" rows
    assert same_network_as("pi0") == ()


def test_the_ray_backend_reaches_every_generation_and_evaluation(tmp_path, capsys):
    """--backend ray [--ray-address] is passed to each dataset generation and each evaluation
    (training scales out with torchrun, not Ray); an address without the backend is refused."""
    s = sweep(tmp_path, main_steps=300, ablation_steps=100, backend="ray", ray_address="auto",
              dev_data=tmp_path / "dev", generate_data=True)
    plan = [c for _, c in s.plan(list(EXPERIMENTS))]
    outer = [c for c in plan if "fvla_drake.eval" in c or "fvla_drake.data.generate" in c]
    assert any("fvla_drake.data.generate" in c for c in outer) and any("fvla_drake.eval" in c for c in outer)
    for c in outer:
        i = c.index("--backend")
        assert c[i:i + 4] == ["--backend", "ray", "--ray-address", "auto"], c
    assert not any("--backend" in c for c in plan if "fvla_drake.train" in c)
    assert not any("--backend" in c for _, c in sweep(tmp_path).plan(list(EXPERIMENTS)))
    assert main(["plan", "--ray-address", "auto", "--runs", str(tmp_path / "r")]) == 2
    assert "--ray-address needs --backend ray" in capsys.readouterr().err


def test_report_pairs_each_row_with_forcevla2_on_the_same_seeds(tmp_path):
    s = sweep(tmp_path)
    tasks = ["press_bottle", "clean_board"]
    for variant, rate in (("forcevla2", 0.9), ("pi0", 0.25)):
        out = tmp_path / f"results/main_table/eval/{variant}"
        fake_summary(out, tasks, rate)
        (out / "episodes.jsonl").write_text("".join(
            json.dumps({"task": t, "seed": 1_000_000 + i, "perturb": None, "success": i < int(rate * 20)}) + "\n"
            for t in tasks for i in range(20)) + '{"task": "press_bo')          # a torn last line is skipped
    out = s.report(["main_table"])["main_table"]
    pair = out["paired"]["pi0"]
    assert pair["reference"] == "forcevla2"
    assert pair["per_task"]["press_bottle"]["a_only"] == 13 and pair["per_task"]["press_bottle"]["b_only"] == 0
    assert pair["all"]["pairs"] == 40 and pair["all"]["p"] < 0.001
    assert out["rows"]["forcevla2"]["per_task"]["press_bottle"]["ci95"] == [0.699, 0.9721]
    table = (tmp_path / "results/main_table/table.md").read_text()
    assert "| π0 | ForceVLA2 | +13 −0 (p < 0.001) | +13 −0 (p < 0.001) | +26 −0 (p < 0.001) |" in table
    assert "Press bottle +65.0 (p < 0.001)" in table


def test_report_keeps_each_evaluated_runs_weights_and_a_lost_run_is_evaluated_from_them(tmp_path):
    import torch

    from fvla_drake.benchmark import BENCHMARK_VERSION
    from fvla_drake.policy import load_pretrained
    from fvla_drake.policy.configuration import tiny_config
    from fvla_drake.policy.modeling import build_policy
    from fvla_drake.policy.normalize import compute_stats
    from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch

    torch.manual_seed(0)
    cfg = tiny_config("forcevla2")
    data = synthetic_batch(cfg, 8, torch.Generator().manual_seed(0))
    stats = compute_stats({k: v.numpy() for k, v in data.items() if isinstance(v, torch.Tensor)})
    run = tmp_path / "runs/forcevla2-30000"
    build_policy(cfg, list(SYNTHETIC_PROMPTS), stats=stats).save_pretrained(run / "final")
    (run / "final/execution.json").write_text('{"execution": {"transition_threshold": 0.8}}')
    fake_summary(tmp_path / "results/main_table/eval/forcevla2", ["press_bottle"], 0.9)
    s = sweep(tmp_path)
    s.report(["main_table"])
    kept = tmp_path / f"results/checkpoints/v{BENCHMARK_VERSION}/forcevla2-30000"
    assert load_pretrained(kept).config.variant == "forcevla2"
    assert json.loads((kept / "execution.json").read_text())["execution"]["transition_threshold"] == 0.8
    assert (kept / "model.safetensors").stat().st_size < 0.6 * (run / "final/model.safetensors").stat().st_size
    before = (kept / "model.safetensors").stat().st_mtime_ns
    s.report(["main_table"])                                    # unchanged weights: not rewritten
    assert (kept / "model.safetensors").stat().st_mtime_ns == before
    # runs/ lost: a row still to evaluate loads the kept weights, and nothing is retrained
    shutil.rmtree(tmp_path / "runs")
    (tmp_path / "results/main_table/eval/forcevla2/summary.json").unlink()
    plan = [c for _, c in s.plan(["main_table"]) if "--out" in c and c[c.index("--out") + 1].endswith("eval/forcevla2")]
    assert plan and plan[0][plan[0].index("--policy") + 1] == str(kept)
    assert not any("fvla_drake.train" in c and "forcevla2" in c for _, c in s.plan(["main_table"]))


def test_a_front_end_reaches_every_rows_training_and_names_its_runs(tmp_path, capsys):
    fe = tmp_path / "fe"
    fe.mkdir()
    (fe / "front_end.safetensors").write_bytes(b"weights")
    sets = (("vision_readout", "keypoints"), ("vision_keypoints", 8), ("vision_frozen", True))
    s = sweep(tmp_path, main_steps=300, ablation_steps=100, variants=("forcevla2", "pi0"), front_end=fe,
              front_end_overrides=sets)
    trains = [c for _, c in s.plan(["main_table"]) if "fvla_drake.train" in c]
    assert len(trains) == 2
    tag = s.front_end_tag()
    assert tag.startswith("-fe") and len(tag) == 11
    for c in trains:
        assert Path(c[c.index("--out") + 1]).name.endswith(f"{tag}-300")
        assert c[c.index("--vision-init") + 1] == str(fe) and "--vision-cache" in c
        assert [c[i + 1] for i, x in enumerate(c) if x == "--set"] == [
            'vision_readout="keypoints"', "vision_keypoints=8", "vision_frozen=true"]
    evals = [c for _, c in s.plan(["main_table"]) if "fvla_drake.eval" in c]
    assert all(tag in c[c.index("--policy") + 1] for c in evals)
    # other weights or other settings: other runs
    unfrozen = sweep(tmp_path, front_end=fe, front_end_overrides=sets[:2])
    assert unfrozen.front_end_tag() != tag and "--vision-cache" not in unfrozen.front_end_flags()
    (fe / "front_end.safetensors").write_bytes(b"other weights")
    assert s.front_end_tag() != tag
    assert sweep(tmp_path).front_end_tag() == "" and sweep(tmp_path).front_end_flags() == []
    # what the CLI refuses
    assert main(["plan", "--front-end-set", "vision_frozen=true", "--runs", str(tmp_path / "r")]) == 2
    assert "needs --front-end" in capsys.readouterr().err
    assert main(["plan", "--front-end", str(tmp_path), "--runs", str(tmp_path / "r")]) == 2
    assert "no front_end.safetensors" in capsys.readouterr().err
    assert main(["plan", "--front-end", str(fe), "--front-end-set", "no_such_field=1", "--runs", str(tmp_path / "r")]) == 2
    assert "--front-end-set" in capsys.readouterr().err


def test_parallel_trainings_run_first_sharing_the_cores_then_the_rest_in_order(tmp_path, monkeypatch):
    import fvla_drake.experiments as ex
    s = sweep(tmp_path, ablation_steps=100, variants=("forcevla2", "pi0"), dev_data=tmp_path / "dev",
              parallel_trainings=2)
    assert "--threads 1" in " ".join(s.train_command("pi0", 100))
    assert "--threads 3" in " ".join(sweep(tmp_path, parallel_trainings=2, threads=3).train_command("pi0", 100))
    assert "--threads" not in sweep(tmp_path).train_command("pi0", 100)          # one at a time: torch's default
    started, calls = [], []

    class FakePopen:
        def __init__(self, cmd):
            started.append(cmd)
            (Path(cmd[cmd.index("--out") + 1]) / "final").mkdir(parents=True)
            self.returncode = 0

        def poll(self):
            return self.returncode

    def fake_call(cmd):
        calls.append(cmd[2])
        out = Path(cmd[cmd.index("--out") + 1]) if "--out" in cmd else None
        if cmd[2] == "fvla_drake.calibrate":
            (Path(cmd[3]) / "execution.json").write_text('{"execution": {}}')
        elif cmd[2] == "fvla_drake.eval":
            fake_summary(out, ["press_bottle"], 0.5)
        return 0

    monkeypatch.setattr(ex.subprocess, "Popen", FakePopen)
    monkeypatch.setattr(ex.subprocess, "call", fake_call)
    s.run(["main_table_short"])
    assert len(started) == 2 and all(c[2] == "fvla_drake.train" for c in started)     # both runs, first
    assert calls == ["fvla_drake.calibrate", "fvla_drake.eval", "fvla_drake.eval"]   # then the plan, in order
    log = (tmp_path / "results/main_table_short/commands.sh").read_text()
    assert log.count("fvla_drake.train") == 2 and log.count("exit 0") == 5


def test_run_parallel_runs_every_job_and_names_the_failures(tmp_path):
    import sys

    from fvla_drake.experiments import run_parallel
    jobs = [(name, [sys.executable, "-c", code]) for name, code in (
        ("a", f"open({str(tmp_path / 'a')!r}, 'w').write('ok')"), ("b", "import sys; sys.exit(3)"),
        ("c", f"open({str(tmp_path / 'c')!r}, 'w').write('ok')"))]
    logged = []
    failed = run_parallel(jobs, 2, lambda name, cmd, rc, s: logged.append((name, rc)))
    assert sorted(logged) == [("a", 0), ("b", 3), ("c", 0)]
    assert (tmp_path / "a").is_file() and (tmp_path / "c").is_file()
    assert len(failed) == 1 and failed[0].startswith("[b] exit 3")


def test_a_row_that_another_table_evaluated_is_read_from_it_not_run_again(tmp_path):
    # Tab. 2's pi0 and FP + ME + CM rows at the main budget are Tab. 1's pi0 and ForceVLA2
    s = sweep(tmp_path, main_steps=300, ablation_steps=300)
    tasks = ["press_bottle", "clean_board"]
    chosen = {"transition_threshold": 0.9, "replan_every": 5, "temporal_ensemble": True}
    for variant, rate in (("forcevla2", 0.9), ("pi0", 0.25)):
        final = tmp_path / f"runs/{variant}-300/final"
        final.mkdir(parents=True)
        execution = chosen if variant == "forcevla2" else {"temporal_ensemble": True}
        (final / "execution.json").write_text(json.dumps({"execution": execution}))
        out = tmp_path / f"results/main_table/eval/{variant}"
        fake_summary(out, tasks, rate)
        summary = json.loads((out / "summary.json").read_text())
        summary.update(policy=f"runs/{variant}-300/final", seed_start=1_000_000,
                       execution={**execution, "transition_every_step": True})
        (out / "summary.json").write_text(json.dumps(summary))
    evals = [c[c.index("--out") + 1] for _, c in s.plan(["fp_me_cm"]) if "fvla_drake.eval" in c]
    assert sorted(Path(o).name for o in evals) == ["fp", "fp_me"]
    out = s.report(["fp_me_cm"])["fp_me_cm"]
    assert set(out["rows"]) == {"pi0", "fp_me_cm"} and out["rows"]["fp_me_cm"]["average_success_rate"] == 0.9
    assert out["shared_evaluations"] == {"pi0": "main_table/eval/pi0", "fp_me_cm": "main_table/eval/forcevla2"}
    table = (tmp_path / "results/fp_me_cm/table.md").read_text()
    assert "FP + ME + CM: `main_table/eval/forcevla2`" in table
    # executed otherwise since (another threshold in the run's execution.json): evaluated anew
    (tmp_path / "runs/forcevla2-300/final/execution.json").write_text(
        json.dumps({"execution": {**chosen, "transition_threshold": 0.8}}))
    evals = [c[c.index("--out") + 1] for _, c in s.plan(["fp_me_cm"]) if "fvla_drake.eval" in c]
    assert sorted(Path(o).name for o in evals) == ["fp", "fp_me", "fp_me_cm"]
    # another budget is another run: nothing shared
    s2 = sweep(tmp_path, main_steps=300, ablation_steps=100)
    assert s2.shared_evaluation(EXPERIMENTS["fp_me_cm"], EXPERIMENTS["fp_me_cm"].evaluations[0]) is None
