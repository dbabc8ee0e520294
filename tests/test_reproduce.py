"""bin/reproduce: the plan, train_views / train_fraction, the report computed from the run outputs, skip and resume."""
import json
import os
import re
import subprocess
import sys
import threading

import numpy as np
import pytest

from flexloc_jax import config as config_lib
from flexloc_jax.data import subsets
from flexloc_jax.lab import reproduce

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------------------ units


class _FakeSplit:
  """The parts of a CachedSplit that train_view_frames reads: 3 views, rows interleaved, timestamps shuffled."""

  def __init__(self):
    view = np.array([0, 1, 0, 2, 0, 1, 0, 0, 1, 0, 2])
    ts = np.arange(len(view))[::-1] * 66  # Later rows are earlier in time.
    self.arrays = {"view": view, "timestamp": ts}
    self.view_names = ["train00", "train01", "train02"]
    self.cache_dir = "fake"


def test_train_view_frames_selects_views_and_holds_out_the_last_frames():
  cfg = config_lib.get_config("none", "tiny")
  split = _FakeSplit()
  trained, held = subsets.train_view_frames(cfg, split)
  np.testing.assert_array_equal(trained, np.arange(11))   # Defaults: every row, none held out.
  assert len(held) == 0
  assert subsets.restrict_train_split(cfg, split) is split
  cfg.data.train_views = ("train00",)
  cfg.data.train_fraction = 0.5
  trained, held = subsets.train_view_frames(cfg, split)
  # View 0 rows 0 2 4 6 7 9; in time order 9 7 6 4 2 0: the first half (earliest) trained on.
  np.testing.assert_array_equal(trained, [6, 7, 9])
  np.testing.assert_array_equal(held, [0, 2, 4])
  cfg.data.train_views = (2, 1)
  cfg.pretrain.enabled = False
  cfg.data.train_fraction = 1.0
  trained, held = subsets.train_view_frames(cfg, split)
  np.testing.assert_array_equal(trained, [1, 3, 5, 8, 10])
  sub = subsets.restrict_train_split(cfg, split)
  assert isinstance(sub, subsets.SubsetSplit) and len(sub) == 5
  np.testing.assert_array_equal(sub.arrays["view"], [1, 2, 1, 1, 2])
  assert sub.view_names == split.view_names
  cfg.pretrain.enabled = True  # pretrain.view 0 is not trained on
  with pytest.raises(ValueError, match="pretrain.view 0 is not among"):
    subsets.train_view_frames(cfg, split)
  cfg.data.train_views = ("train09",)
  with pytest.raises(ValueError, match="'train09' is not a train view"):
    subsets.train_view_frames(cfg, split)


def test_select_fraction_takes_the_frames_after_the_trained_ones_for_model_selection():
  cfg = config_lib.get_config("none", "tiny")
  split = _FakeSplit()
  assert subsets.selection_split(cfg, split) is None  # default: select on the val views
  cfg.data.train_views = ("train00",)
  cfg.data.train_fraction = 0.5
  cfg.data.select_fraction = 1 / 3
  # View 0 in time order 9 7 6 | 4 2 | 0: trained on the first half, the next third selects, the rest held out.
  trained, selected, held = subsets.train_view_parts(cfg, split)
  np.testing.assert_array_equal(trained, [6, 7, 9])
  np.testing.assert_array_equal(selected, [2, 4])
  np.testing.assert_array_equal(held, [0])
  np.testing.assert_array_equal(subsets.train_view_frames(cfg, split)[1], [0])  # --split=heldout: the rest only
  sel = subsets.selection_split(cfg, split)
  assert isinstance(sel, subsets.SubsetSplit) and list(sel.indices) == [2, 4]
  cfg.data.select_fraction = 0.6
  with pytest.raises(ValueError, match=r"select_fraction: expected in \[0, 1 - data.train_fraction = 0.5\]"):
    subsets.train_view_parts(cfg, split)
  cfg.data.select_fraction = 0.01  # rounds to no frame of a 6-frame view
  with pytest.raises(ValueError, match="selects no frame"):
    subsets.train_view_parts(cfg, split)


def test_holdout_blocks_cut_a_view_into_whole_blocks_in_a_fixed_random_order():
  cfg = config_lib.get_config("none", "tiny")
  split = _FakeSplit()
  cfg.data.train_views = ("train00",)
  cfg.data.train_fraction = 2 / 3
  cfg.data.holdout_block_s = 0.264
  # View 0 in time order: rows 9 7 6 4 2 0 at 0, 132, 198, 330, 462, 594 ms from its first frame, so 264 ms
  # blocks are (9 7 6) (4 2) (0). Two of the three blocks are trained on, one is held out, each whole.
  trained, held = subsets.train_view_frames(cfg, split)
  blocks = [{6, 7, 9}, {2, 4}, {0}]
  assert set(held) in blocks
  assert set(trained) == set().union(*(b for b in blocks if b != set(held)))
  cfg.data.holdout_block_s = 0.0  # in time order: the view's last third held out
  np.testing.assert_array_equal(subsets.train_view_frames(cfg, split)[1], [0, 2])
  cfg.data.holdout_block_s = -1.0
  with pytest.raises(ValueError, match=r"holdout_block_s: expected seconds >= 0"):
    subsets.train_view_frames(cfg, split)
  cfg.data.holdout_block_s = 1.0  # one block: two thirds of it round to all of it, nothing held out
  with pytest.raises(ValueError, match=r"holds out no frame of the trained views \(too few blocks"):
    subsets.train_view_frames(cfg, split)

  class Long:  # one view of 300 frames at 66 ms, rows in a shuffled order
    view_names = ["train00"]
    cache_dir = "fake"
    arrays = {"view": np.zeros(300, np.int64), "timestamp": np.random.default_rng(0).permutation(300) * 66}

  cfg.data.train_fraction, cfg.data.select_fraction, cfg.data.holdout_block_s = 0.7, 0.1, 0.66  # 10 frames
  parts = subsets.train_view_parts(cfg, Long)
  block_of = Long.arrays["timestamp"] // 660
  got = [sorted(set(block_of[p])) for p in parts]
  assert [len(g) for g in got] == [21, 3, 6] and sorted(sum(got, [])) == list(range(30))  # 70/10/20% of blocks
  assert [len(p) for p in parts] == [210, 30, 60]  # every frame of a block in one part
  gaps = np.diff(got[2])
  assert len(set(gaps)) > 1, got[2]  # not every k-th block: a lap-length block would alias the track
  cfg.seed = 7  # the split is the same for every training seed
  assert all(np.array_equal(a, b) for a, b in zip(parts, subsets.train_view_parts(cfg, Long)))


def test_plan_quick_full_overrides_and_commands(tmp_path):
  default = reproduce.make_plan(str(tmp_path), "cpu", reproduce.FULL_SEEDS, quick=False)
  assert {"early", "condconv", "cln", "both", "late", "pose_token", "cross_attention", "condconv-nodropout",
          "condconv-nopretrain", "cln-nopretrain", "early-1view", "late-1view", "early-sameview"} == {
              r.row.name for r in default}
  full = reproduce.make_plan(str(tmp_path), "cpu", reproduce.FULL_SEEDS, quick=False, steps_study=True)
  assert {r.row.name for r in full} - {r.row.name for r in default} == {"early-3x", "cln-3x"}
  named = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=False, variants=["cln-3x"])
  assert [r.name for r in named] == ["cln-3x-seed0"]  # naming an opt-in row runs it
  per_row = {r.name: (3 if r.seeds == "all" else 1) for r in reproduce.PLAN}  # the opt-in rows included
  assert len(full) == sum(per_row.values()) and per_row["condconv"] == 3 and per_row["early-1view"] == 1
  plan_steps, plan_pre = reproduce.STEPS["cpu"]["full"]
  slow = {"late", "both", "condconv", "condconv-nodropout", "condconv-nopretrain", "late-1view"}  # more budget
  assert all(r.steps == round(plan_steps * r.row.steps_factor *
                              (reproduce.SLOW_STEPS_SCALE if r.row.name in slow else 1)) for r in full)
  assert {r.row.name for r in full if r.row.steps_scale != 1} == slow and reproduce.SLOW_STEPS_SCALE > 1
  assert [r.steps for r in full if r.name.startswith(("cln-3x", "condconv-seed0"))] == [2100, 1050]
  studies = reproduce.make_plan(str(tmp_path), "cpu", 2, quick=False, studies=True)
  assert {r.name: r.steps for r in studies if r.row.study in ("placements", "identity") and r.seed == 0} == {
      "early-views1-seed0": 700, "early-views3-seed0": 700, "early-views6-seed0": 700, "condconv-views1-seed0": 1050,
      "condconv-views3-seed0": 1050, "condconv-views6-seed0": 1050, "condconv-nodeid-seed0": 1050}
  # seed-major, and within a seed the longest runs first
  assert [r.seed for r in full] == sorted(r.seed for r in full)
  assert all(a.steps >= b.steps for a, b in zip(full, full[1:]) if a.seed == b.seed)
  assert all(r.pretrain_steps == plan_pre for r in full)
  quick = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, steps=7, variants=["cln", "cln-3x"])
  assert [(r.name, r.steps) for r in quick] == [("cln-seed0", 7)]  # --quick leaves the 3x rows out
  quick = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, steps=7, variants=["early-1view", "condconv-nodropout"])
  assert [r.name for r in quick] == ["condconv-nodropout-seed0", "early-1view-seed0"]
  nodrop, one_view = quick
  assert nodrop.overrides()["train.modality_keep_prob"] == 1.0
  cmd = one_view.train_command()
  assert cmd[0] == sys.executable and cmd[1].endswith("bin/train")
  assert "--config.data.train_views=(0,)" in cmd and "--config.train.num_steps=7" in cmd
  # the one-view model: 10 validations (7 steps: each), selected on its own view's next frames, not the val views
  assert "--config.train.eval_every=1" in cmd and "--config.data.select_fraction=0.1" in cmd
  assert f"--config.data.holdout_block_s={reproduce.SAME_VIEW_BLOCK_S['cpu']}" in cmd  # across the recording
  assert "--config.train.eval_every=1" in nodrop.train_command()  # the others: 10 validations (7 steps: each)
  assert one_view.row.splits == ("test", "heldout")
  # Params / MACs (summary.json) once per main row: its first seed's test evaluation; the others skip it.
  assert all("--nosummary" in one_view.eval_command(s) for s in one_view.row.splits)
  main = reproduce.make_plan(str(tmp_path), "cpu", 2, quick=False, variants=["cln"])
  assert ["--nosummary" in r.eval_command("test") for r in main] == [False, True]
  assert one_view.workdir == str(tmp_path / "runs" / "early-1view-seed0")
  with pytest.raises(ValueError, match="unknown nope"):
    reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["nope"])
  env = reproduce.child_env(str(tmp_path), jobs=2)
  assert reproduce.SERIAL_XLA_FLAGS in env["XLA_FLAGS"]
  assert "--xla_force_host_platform_device_count=1" in env["XLA_FLAGS"]  # bin/train: no extra host devices
  assert "JAX_COMPILATION_CACHE_DIR" in env  # the test session's cache (conftest), else OUT/.xla-cache


def test_a_late_workdir_without_calibration_for_its_best_step_is_evaluated_with_calibrate(tmp_path):
  """A late-fusion run trained before bin/train wrote calibration.json (or one fitted for another checkpoint) gets
  bin/evaluate --calibrate, and its earlier evaluation is not taken as finished; other models never do."""
  from flexloc_jax.lab.reproduce import runner
  late, early = (next(r for r in reproduce.make_plan(str(tmp_path), "tiny", 1, quick=False) if r.row.name == n)
                 for n in ("late", "early"))
  for run in (late, early):
    os.makedirs(run.workdir)
    json.dump({"best_step": 6, "steps": 6, "test": {}}, open(os.path.join(run.workdir, "results.json"), "w"))
    os.makedirs(run.eval_dir("test"))
    json.dump({"headline": "frame", "runs": [{"checkpoint": "best", "step": 6}]},
              open(os.path.join(run.eval_dir("test"), "report.json"), "w"))
  assert runner.calibration_missing(late) and not runner.calibration_missing(early)
  assert not runner.eval_finished(late, "test") and runner.eval_finished(early, "test")
  for step, missing in ((5, True), (6, False)):
    json.dump({"step": step}, open(os.path.join(late.workdir, "calibration.json"), "w"))
    assert runner.calibration_missing(late) == missing
  json.dump({"headline": "kalman", "runs": [{"checkpoint": "best", "step": 6, "calibration": {"step": 6}}]},
            open(os.path.join(late.eval_dir("test"), "report.json"), "w"))
  assert runner.eval_finished(late, "test")


def test_another_placement_gets_its_own_dataset_and_the_runs_name_it(tmp_path):
  assert config_lib.get_config("none", "cpu").data.sim_placement == reproduce.DEFAULT_PLACEMENT
  from flexloc_jax.sim import simulate
  assert simulate.DEFAULT_PLACEMENT == reproduce.DEFAULT_PLACEMENT
  assert reproduce.dataset_root("cpu", "sectors") is None  # the config's data/synthetic-cpu
  root = reproduce.dataset_root("cpu", "uniform")
  assert root == os.path.join(reproduce.ROOT, "data", "synthetic-cpu-uniform")
  assert reproduce.dataset_root("cpu", "uniform", "rel/dir") == os.path.abspath("rel/dir")
  with pytest.raises(ValueError, match="--placement=rig: expected one of sectors, uniform"):
    reproduce.dataset_root("cpu", "rig")
  uniform = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["early"], data_root=root,
                                placement="uniform")[0].train_command()
  assert "--config.data.sim_placement=uniform" in uniform and f"--config.data.root={root}" in uniform
  default = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["early"])[0].train_command()
  assert not any("sim_placement" in a or "data.root" in a for a in default)
  # The motivation row trains on its own dataset: the plan's, every train view at one placement.
  one = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["early-1view"])[0].overrides()
  assert one["data.root"] == "data/synthetic-cpu-oneplacement"  # relative, as the config's data.root
  assert one["data.sim_one_train_placement"] is True and "data.sim_seed" not in one
  absent = str(tmp_path / "not-yet")  # simulated later by the runner, with the config's simulator settings
  one = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["early-1view"], data_root=absent,
                            placement="uniform")[0].overrides()
  assert one["data.root"] == f"{absent}-oneplacement" and one["data.sim_placement"] == "uniform"
  sim = tmp_path / "sim"  # a simulated root: its variant is simulated with the same preset and seed
  sim.mkdir()
  (sim / "views.json").write_text(json.dumps({"preset": "tiny", "seed": 4, "views": []}))
  one = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["early-1view"], data_root=str(sim))
  assert (one[0].overrides()["data.sim_preset"], one[0].overrides()["data.sim_seed"]) == ("tiny", 4)
  (sim / "views.json").unlink()  # real recordings: no one-placement variant shares their val and test views
  assert reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["early-1view"], data_root=str(sim)) == []


def test_compare_and_spread():
  a = {"average": {"mean": 10.0, "std": 1.0}}
  b = {"average": {"mean": 20.0, "std": 2.0}}
  c = reproduce.compare(a, b)
  assert c["improvement_pct"] == pytest.approx(50.0) and c["beyond_spread"] is True
  c = reproduce.compare(a, {"average": {"mean": 12.0, "std": 1.5}})
  assert c["beyond_spread"] is False
  c = reproduce.compare(b, a)  # worse by 10 cm, spread 3 cm: separated, in the worse direction
  assert c["beyond_spread"] is True and c["gap_cm"] == pytest.approx(-10.0)
  assert "worse by more than the seed spread" in reproduce._verdict(c, "cln", "early")
  assert reproduce.compare(a, {"average": {"mean": 12.0, "std": None}})["beyond_spread"] is None
  assert reproduce._paper_pct("condconv", "early") == pytest.approx(46.84, abs=0.01)
  assert reproduce._paper_pct("cln", "early") == pytest.approx(17.94, abs=0.01)


def test_coverage_convergence_claims_and_ablation_verdicts_are_computed():
  from flexloc_jax.lab.reproduce import report
  ms = lambda m, sd=None: {"mean": m, "std": sd}
  aggs = {"early": {"coverage_1sigma": ms(0.62), "coverage_2sigma": ms(0.90)},
          "condconv": {"coverage_1sigma": ms(0.40), "coverage_2sigma": ms(0.90),
                       "subsets": {"depth": ms(50.0), "radar": ms(80.0), "camera": ms(30.0)}},
          "condconv-nodropout": {"subsets": {"depth": ms(150.0), "radar": ms(60.0), "camera": ms(20.0)}}}
  row = lambda: type("Row", (), {})()
  rows = {"early": {"row": row(), "runs": [{"name": "early-seed0", "val_curve": [(10, 100.0, None),
                                                  (70, 50.0, None), (100, 49.0, None)]}]},
          "condconv": {"row": row(), "runs": [{"name": "condconv-seed0", "val_curve": [(10, 100.0, None),
                                                     (70, 50.0, None), (100, 40.0, None)]}]},
          "early-1view": {"row": row(), "runs": [{"name": "early-1view-seed0", "val_curve": [(100, 9.0, None)]}]}}
  got = {c["claim"].split(":")[0]: c for c in report.claims(rows, aggs, {}, None)}
  assert got["early"]["holds"] is True and got["early"]["value"] == "62% / 90%"
  assert got["condconv"]["holds"] is False  # 40% 1-sigma: over-confident
  assert got["cln"]["holds"] is None        # no run: missing, not guessed
  flat = next(c for c in got.values() if c["claim"].startswith("every run converged"))
  # early: 50 -> 49 over the last 30% (2%), condconv: 50 -> 40 (20%); a one-point curve is not counted.
  assert flat["holds"] is False and flat["value"] == "worst condconv-seed0: 20.0% (1/2 runs flat)"
  verdict = report._dropout_verdict(aggs)
  assert "better on 1 of 2 subsets" in verdict and "mean 65.0 cm with it, 105.0 cm without" in verdict
  assert "it helps" in verdict


def test_the_learning_table_marks_a_run_selected_on_its_own_views():
  from flexloc_jax.lab.reproduce import report
  run = lambda name, data: {"name": name, "val_curve": [(10, 50.0, 0.8)], "config": {"data": data},
                            "splits": {"test": {"r2": 0.5, "average": 40.0}}}
  rows = {"early": {"runs": [run("early-seed0", {})]},
          "early-1view": {"runs": [run("early-1view-seed0", {"select_fraction": 0.1})]}}
  text = "\n".join(report._learning_section(rows))
  assert "| early-seed0 | 1 | 0.80 | yes |" in text and "| early-1view-seed0 † | 1 | 0.80 | yes |" in text


def test_the_motivation_table_has_each_one_view_model_beside_the_same_model_on_every_view():
  from flexloc_jax.lab.reproduce import report

  def split(views, headline):
    return {"views": views, "average": float(np.mean(list(views.values()))), "p90": 1.0, "subsets": {},
            "headline": headline}

  def one_view(same_cm, new_cms, headline):
    return {"runs": [{"config": {"data": {"train_views": [0], "train_fraction": 0.7, "select_fraction": 0.1,
                                          "holdout_block_s": 2.0, "sim_one_train_placement": True}},
                      "steps": 700 if headline == "frame" else 1050,
                      "splits": {"heldout": split({"train00": same_cm}, headline),
                                 "test": split(dict(zip(("test00", "test01"), new_cms)), headline)}}]}

  rows = {"early-1view": one_view(10.0, (100.0, 140.0), "frame"), "late-1view": one_view(20.0, (50.0, 70.0), "kalman")}
  aggs = {name: report._agg(e) for name, e in rows.items()}
  aggs["late"] = report._agg({"runs": [{"splits": {"test": split({"test00": 24.0, "test01": 26.0}, "kalman")}}]})
  got = report._motivation(rows, aggs)
  assert got["ratio"] == pytest.approx(12.0) and got["late"]["ratio"] == pytest.approx(3.0)  # 120 / 10, 60 / 20
  assert got["late"]["same_view"]["mean"] == 20.0 and got["late"]["new_views"]["mean"] == 60.0
  table = got["table"].splitlines()
  assert "| early fusion, one view | 10.00 | 100.00 | 140.00 | **120.00** |" in table
  assert "| late fusion, one view | 20.00 | 50.00 | 70.00 | **60.00** |" in table
  assert "| late fusion, all train views | — | 24.00 | 26.00 | **25.00** |" in table
  assert "early fusion, all train views" not in got["table"]  # no early run on every view: no row
  assert "Late fusion (pose transform + Kalman), 1050 steps, trained on train view(s) train00" in got["text"]
  assert "only: 20.00 cm on held-out frames of that view, 60.00 cm on the unseen test views (3.0x)" in got["text"]
  assert "by its kalman estimate" in table[0] and "observers are weighted" in table[0]
  early_only = report._motivation({"early-1view": rows["early-1view"]}, aggs)
  assert "late" not in early_only and "late fusion" not in early_only["table"].lower()
  late_only = report._motivation({"late-1view": rows["late-1view"]}, aggs)  # a failed early row hides nothing
  assert "ratio" not in late_only and late_only["late"]["ratio"] == pytest.approx(3.0)
  assert "| late fusion, one view | 20.00 |" in late_only["table"]


def test_training_length_pairs_each_main_row_with_its_longer_row_over_the_seeds_both_finished():
  from flexloc_jax.lab.reproduce import report

  def run(seed, cm, steps, best, cov1=0.7):
    split = {"views": {"test00": cm}, "average": cm, "p90": 2 * cm, "r2": 0.9, "coverage_1sigma": cov1,
             "coverage_2sigma": 0.95, "subsets": {}, "headline": "frame"}
    curve = [(steps // 2, cm + 10.0, None), (best, cm - 1.0, None), (steps, cm, None)]  # best val: cm - 1
    return {"seed": seed, "steps": steps, "best_step": best, "splits": {"test": split}, "val_curve": curve}

  rows = {"cln": {"runs": [run(0, 30.0, 700, 700), run(1, 34.0, 700, 630), run(2, 26.0, 700, 560)]},
          "cln-3x": {"runs": [run(0, 24.0, 2100, 2100, 0.6), run(1, 26.0, 2100, 1890, 0.7)]},  # no seed 2
          "early": {"runs": [run(0, 70.0, 700, 420)]}}  # no longer row: left out
  doc = report._training_length(rows)
  assert list(doc["rows"]) == ["cln"] and "cln_vs_early_pct" not in doc
  t = doc["rows"]["cln"]
  # only the seeds both rows finished: 0 and 1 (32 +- 2.83 cm, 25 +- 1.41 cm)
  assert t["seeds"] == [0, 1] and t["best_steps"] == [700, 630] and t["long_best_steps"] == [2100, 1890]
  assert t["cm"]["mean"] == pytest.approx(32.0) and t["long_cm"]["mean"] == pytest.approx(25.0)
  assert t["cm"]["std"] == pytest.approx(np.std([30.0, 34.0], ddof=1))
  assert t["val_best_cm"]["mean"] == pytest.approx(31.0) and t["long_val_best_cm"]["mean"] == pytest.approx(24.0)
  assert t["long_coverage_1sigma"]["mean"] == pytest.approx(0.65) and t["coverage_1sigma"]["mean"] == pytest.approx(0.7)
  text = "\n".join(report._training_length_section(doc))
  assert "| FlexLoc-light (CLN) | 2 | 32.00" in text and "of 2100) | +21.9% | 31.00 ± 2.83 / 24.00 ± 1.41 |" in text
  assert "| 70% / 95%; 65% / 95% |" in text
  rows["early-3x"] = {"runs": [run(0, 60.0, 2100, 2100)]}
  doc = report._training_length(rows)  # both longer rows: CLN's against early fusion's at 3x (25 vs 60 cm)
  assert list(doc["rows"]) == ["early", "cln"] and doc["cln_vs_early_pct"] == pytest.approx(100 * 35 / 60)
  assert report._training_length({"early": rows["early"]}) == {}


def test_identity_study_compares_node_identity_with_the_pose_over_the_node_id_seeds(tmp_path):
  from flexloc_jax.lab.reproduce import report, studies

  def run(seed, cm):
    split = {"views": {"test00": cm}, "average": cm, "p90": 2 * cm, "r2": 0.5, "coverage_1sigma": 0.7,
             "coverage_2sigma": 0.9, "subsets": {}, "headline": "frame",
             "constant": {"average": 120.0, "r2": 0.0}}
    return {"seed": seed, "splits": {"test": split}}

  rows = {"early": {"runs": [run(0, 70.0), run(1, 74.0), run(2, 90.0)]},
          "condconv": {"runs": [run(0, 28.0), run(1, 32.0), run(2, 10.0)]},
          "condconv-nodeid": {"runs": [run(0, 31.0), run(1, 33.0)]}}  # seed 2 missing: seeds 0 and 1 only
  aggs_of = lambda entry, seeds: report._agg({"runs": [r for r in entry["runs"] if seeds is None or r["seed"] in seeds]})
  st = studies.identity_study(rows, aggs_of)
  assert st["seeds"] == [0, 1]
  assert st["models"]["early"]["average"]["mean"] == pytest.approx(72.0)
  assert st["models"]["condconv"]["average"]["mean"] == pytest.approx(30.0)
  # (72 - 32) / (72 - 30): node identity recovers 95% of the gain; the pose is 2 cm better, inside 1.41 + 2.83 cm.
  assert st["identity_share_pct"] == pytest.approx(100 * 40 / 42)
  pv = st["pose_vs_identity"]
  assert pv["gap_cm"] == pytest.approx(2.0) and pv["beyond_spread"] is False
  assert pv["spread_cm"] == pytest.approx(np.std([28.0, 32.0], ddof=1) + np.std([31.0, 33.0], ddof=1))
  text = "\n".join(studies._identity_section(st))
  assert "| CondConv, node identity | the node's one-hot index | 2 | 32.00 ± 1.41 |" in text
  assert "| Constant (train mean) | | | 120.00 ± 0.00 | 0.00 ± 0.00 | |" in text and "recovers 95% of CondConv's gain" in text
  assert "+2.00 cm of error in the poses' favour, inside the seed spread" in text
  assert "seed(s) that every row finished" in text
  studies._identity_figure(str(tmp_path / "id.png"), st)
  assert os.path.getsize(tmp_path / "id.png") > 1000
  assert studies.identity_study({"early": rows["early"]}, aggs_of) == {}
  rows["condconv"]["runs"] = rows["condconv"]["runs"][1:]  # condconv lacks seed 0: seed 1 is the only pair
  assert studies.identity_study(rows, aggs_of)["seeds"] == [1]
  rows["condconv"]["runs"] = [run(1, 80.0)]                 # no gain over early fusion: no share
  assert studies.identity_study(rows, aggs_of)["identity_share_pct"] is None


def test_the_report_keeps_a_copy_of_views_json_for_a_checkout_without_the_dataset(tmp_path):
  from flexloc_jax.lab.reproduce import studies
  data, out = tmp_path / "data", tmp_path / "out"
  data.mkdir(), out.mkdir()
  doc = {"views": [{"name": "train00", "split": "train"}, {"name": "test00", "split": "test"}]}
  (data / "views.json").write_text(json.dumps(doc))
  config = {"data": {"root": str(data)}}
  rows = {"early": {"runs": [{"config": config}]}}
  other = tmp_path / "other"                         # a second dataset's runs in the same OUT
  other.mkdir()
  doc2 = {"views": [{"name": "train00", "split": "train"}, {"name": "train01", "split": "train"}]}
  (other / "views.json").write_text(json.dumps(doc2))
  config2 = {"data": {"root": str(other)}}
  rows["cln"] = {"runs": [{"config": config2}]}
  studies.keep_views(str(out), rows)
  os.remove(data / "views.json")                     # a clean checkout: the datasets are not there
  os.remove(other / "views.json")
  studies.keep_views(str(out), rows)                 # nothing to copy: the copies stay
  assert studies._views_json(config, str(out)) == doc and studies._views_json(config) is None
  assert studies._views_json(config2, str(out)) == doc2  # each run gets its own dataset's copy
  assert studies._views_json({"data": {"root": str(tmp_path / "third")}}, str(out)) is None
  assert studies._train_view_count({"early": rows["early"]}, str(out)) == 1
  (data / "views.json").write_text("{truncated")     # a corrupt dataset file: the copy stays, no crash
  studies.keep_views(str(out), rows)
  assert studies._views_json(config2, str(out)) == doc2 and studies._views_json(config, str(out)) == doc


# ------------------------------------------------------------------------------------------ end to end


def _reproduce(out, data, *extra, env=None):
  cmd = [sys.executable, os.path.join(ROOT, "bin", "reproduce"), "--size=tiny", "--seeds=1", "--steps=2",
         "--pretrain_steps=1", f"--out={out}", f"--data_root={data}", *extra]
  return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=900)


def _check_report_matches_runs(out, names):
  """REPORT.md's Table I rows and report.json hold exactly the numbers of each run's eval-test/report.json."""
  doc = json.load(open(os.path.join(out, "report.json")))
  text = open(os.path.join(out, "REPORT.md")).read()
  for name in names:
    ev = json.load(open(os.path.join(out, "runs", f"{name}-seed0", "eval-test", "report.json")))
    stats = ev["runs"][0]["estimators"][ev["headline"]]
    agg = doc["aggregates"][name]
    assert agg["average"]["mean"] == pytest.approx(stats["view_average_cm"])
    assert agg["p90"]["mean"] == pytest.approx(stats["overall"]["p90_cm"])
    for v, s in stats["views"].items():
      assert agg["views"][v]["mean"] == pytest.approx(s["mean_cm"])
    row = next(line for line in text.splitlines() if line.startswith(f"| {reproduce.LABELS[name]} | 1 |"))
    assert f"**{stats['view_average_cm']:.2f}**" in row
    for s in stats["views"].values():
      assert f"{s['mean_cm']:.2f}" in row
    for sub, value in ev["modality_subsets"].items():
      assert agg["subsets"][sub]["mean"] == pytest.approx(value["estimators"][ev["headline"]]["view_average_cm"]["mean"])
  for section in ("## Headline", "## Table I analogue", "## CDF of all methods", "## Overhead against early fusion",
                  "## Modality-dropout ablation", "## Pretraining ablation", "## Findings", "## Motivation study",
                  "## Runs"):
    assert section in text
  assert "`docs/FINDINGS.md`" in text
  assert re.search(r"Report written from commit `[0-9a-f]{40}`", text)
  assert "bin/reproduce --size=tiny --seeds=1" in text and "Wall time of that invocation" in text
  assert os.path.getsize(os.path.join(out, "cdf.png")) > 1000
  return doc, text


@pytest.mark.slow  # ~250 s cold on 2 cores (two tiny ResNet runs in subprocesses); the whole-plan test covers it too
def test_reproduce_end_to_end_skip_and_report_only(tmp_path):
  out, data = str(tmp_path / "out"), str(tmp_path / "data")
  first = _reproduce(out, data, "--variants=early,condconv", "--jobs=2")
  assert first.returncode == 0, first.stderr[-3000:]
  assert "[2/2 finished]" in first.stderr
  doc, text = _check_report_matches_runs(out, ["early", "condconv"])
  assert "CondConv) vs Early fusion (no pose)** on the unseen test views" in text
  assert "one seed" in text  # one seed: the spread cannot be told
  overhead = doc["overhead"]["condconv"]
  summary = json.load(open(os.path.join(out, "runs", "condconv-seed0", "eval-test", "summary.json")))
  assert overhead["extra_params"] == summary["overhead"]["extra_params"] > 0
  assert f"{summary['variant']['params']:,}" in text
  rec = json.load(open(os.path.join(out, "runs", "early-seed0", "reproduce.json")))
  assert rec["status"] == "done" and rec["train_wall_s"] > 0 and "--config.seed=0" in rec["train_command"]

  # A rerun skips the finished runs: no child process, the logs untouched.
  log = os.path.join(out, "runs", "early-seed0", "train.log")
  before = os.path.getmtime(log), os.path.getsize(log)
  again = _reproduce(out, data, "--variants=early,condconv")
  assert again.returncode == 0, again.stderr[-3000:]
  assert again.stderr.count("finished earlier, skipped") == 2 and "to do" not in again.stderr
  assert (os.path.getmtime(log), os.path.getsize(log)) == before

  # --report-only (hyphen spelling too) regenerates the report from the runs alone.
  os.remove(os.path.join(out, "REPORT.md"))
  os.remove(os.path.join(out, "cdf.png"))
  only = _reproduce(out, data, "--variants=early,condconv", "--report-only")
  assert only.returncode == 0, only.stderr[-3000:]
  assert "skipped" not in only.stderr
  doc2, text2 = _check_report_matches_runs(out, ["early", "condconv"])
  assert doc2["aggregates"] == doc["aggregates"]
  # Its command line stays the last training invocation's.
  invocations = [json.loads(x) for x in open(os.path.join(out, "reproduce-log.jsonl"))]
  assert len(invocations) == 2 and not any(i["report_only"] for i in invocations)
  # Both training invocations are listed, each with the runs it trained (2, then none).
  listed = [line for line in text2.splitlines() if line.startswith("  - ") and "bin/reproduce --size=tiny" in line]
  assert [line.rsplit(", ", 1)[-1] for line in listed] == ["2 run(s) trained.", "0 run(s) trained."], listed


@pytest.mark.slow  # 10 s: a bin/reproduce process (CI's slow tier runs it)
def test_reproduce_reports_a_failing_run_and_goes_on(tmp_path):
  out, data = str(tmp_path / "out"), str(tmp_path / "data")
  # A workdir that holds another run: that run fails with a clear line, the report still comes out.
  os.makedirs(os.path.join(out, "runs", "early-seed0"))
  with open(os.path.join(out, "runs", "early-seed0", "reproduce.json"), "w") as fh:
    json.dump({"identity": {"config": "configs/late.py:tiny", "overrides": {}}}, fh)
  res = _reproduce(out, data, "--variants=early")
  assert res.returncode == 1
  assert "early-seed0: FAILED" in res.stderr and "holds a different run" in res.stderr
  assert res.stderr.strip().splitlines()[-1].startswith("error: 1 run(s) failed: early-seed0")
  text = open(os.path.join(out, "REPORT.md")).read()
  assert "Missing or failed runs (1)" in text and "holds a different run" in text


@pytest.mark.slow
def test_reproduce_whole_plan_at_tiny_size_with_resume(tmp_path):
  out, data = str(tmp_path / "out"), str(tmp_path / "data")
  res = _reproduce(out, data, "--jobs=2", "--steps-study")
  assert res.returncode == 0, res.stderr[-3000:]
  names = [r.name for r in reproduce.PLAN if r.study == "main"]
  doc, text = _check_report_matches_runs(out, names)
  ev = json.load(open(os.path.join(out, "runs", "early-1view-seed0", "eval-heldout", "report.json")))
  assert list(ev["availability"]) == ["train00"]  # held-out frames of the trained view only
  assert doc["motivation"]["same_view"]["mean"] == pytest.approx(ev["runs"][0]["estimators"]["frame"]["view_average_cm"])
  assert "early fusion, one view" in text and "without modality dropout" in text and "from scratch" in text
  late = json.load(open(os.path.join(out, "runs", "late-1view-seed0", "eval-heldout", "report.json")))
  assert list(late["availability"]) == ["train00"] and "late fusion, one view" in text
  assert doc["motivation"]["late"]["same_view"]["mean"] == pytest.approx(
      late["runs"][0]["estimators"][late["headline"]]["view_average_cm"])
  assert set(doc["pretraining"]) == {"condconv", "cln"}
  assert set(doc["training_length"]["rows"]) == {"early", "cln"} and "## Training length" in text
  # A later invocation without --steps-study still reports the opt-in runs that are finished.
  only = _reproduce(out, data, "--report-only")
  assert only.returncode == 0, only.stderr[-3000:]
  assert "## Training length" in open(os.path.join(out, "REPORT.md")).read()
  cfg = json.load(open(os.path.join(out, "runs", "condconv-nodropout-seed0", "config.json")))
  assert cfg["train"]["modality_keep_prob"] == 1.0
  # More steps: the finished runs resume from their checkpoints instead of starting again.
  more = _reproduce(out, data, "--variants=early", "--steps=3")
  assert more.returncode == 0, more.stderr[-3000:]
  assert "from step 2" in open(os.path.join(out, "runs", "early-seed0", "train.log")).read()
  assert json.load(open(os.path.join(out, "runs", "early-seed0", "results.json")))["steps"] == 3


@pytest.mark.slow
def test_calibration_ratios_come_from_the_same_view_and_unseen_view_evaluations(tmp_path):
  """The benchmark's calibration check (early fusion's unseen-view over same-view error) and the one-view
  degradation are computed from the runs' own bin/evaluate reports, held-out frames and test views alike."""
  out, data = str(tmp_path / "out"), str(tmp_path / "data")
  res = _reproduce(out, data, "--variants=early-sameview,early-1view")
  assert res.returncode == 0, res.stderr[-3000:]
  doc = json.load(open(os.path.join(out, "report.json")))
  text = open(os.path.join(out, "REPORT.md")).read()

  def average(name, split):
    ev = json.load(open(os.path.join(out, "runs", f"{name}-seed0", f"eval-{split}", "report.json")))
    return ev["runs"][0]["estimators"][ev["headline"]]["view_average_cm"], ev

  same, ev_same = average("early-sameview", "heldout")
  new, _ = average("early-sameview", "test")
  assert set(ev_same["availability"]) == {"train00", "train01", "train02", "train03"}  # every train view
  claim = next(c for c in doc["claims"] if "same-view error about" in c["claim"])
  assert claim["value"].startswith(f"{new / same:.2f} ")
  one = next(c for c in doc["claims"] if "one-view" in c["claim"])
  one_same, _ = average("early-1view", "heldout")
  one_new, _ = average("early-1view", "test")
  assert one["value"] == f"{one_new / one_same:.2f}x"
  assert "## The paper's claims on this benchmark" in text and claim["claim"] in text
  # Runs the claims need but this invocation did not train are reported as missing, not guessed.
  assert next(c for c in doc["claims"] if c["claim"].startswith("condconv at least"))["holds"] is None


def test_the_plan_datasets_are_prepared_side_by_side_and_every_failure_is_named(tmp_path, monkeypatch):
  from flexloc_jax.lab.reproduce import runner
  runs = reproduce.make_plan(str(tmp_path), "cpu", 1, quick=True, variants=["early", "early-1view"])
  calls, barrier = [], threading.Barrier(2, timeout=10)

  def fake(size, root, env, placement, one_train_placement=False):
    calls.append((root, one_train_placement))
    barrier.wait()  # both children at once: a serial preparation would time out here
    raise RuntimeError(f"data preparation of {root} failed: boom")

  monkeypatch.setattr(runner, "prepare_data", fake)
  with pytest.raises(RuntimeError) as err:
    runner.run_all(runs, str(tmp_path), jobs=2, size="cpu")
  assert sorted(calls, key=str) == sorted([(None, False), ("data/synthetic-cpu-oneplacement", True)], key=str)
  assert "of None failed" in str(err.value) and "of data/synthetic-cpu-oneplacement failed" in str(err.value)
  assert not os.path.exists(os.path.join(str(tmp_path), "runs"))  # nothing trained


def test_a_signal_is_forwarded_to_the_children_and_no_new_child_starts(tmp_path):
  """SIGTERM to bin/reproduce reaches the running bin/train children (they save a checkpoint and exit 0); after
  it no new child starts. Fake children here: a process that records the signal it gets."""
  import signal
  import threading
  import time
  marker = tmp_path / "got"
  child = [sys.executable, "-c",
           "import signal, sys, time\n"
           f"signal.signal(signal.SIGTERM, lambda s, f: (open({str(marker)!r}, 'w').write('TERM'), sys.exit(0)))\n"
           "print('child' + '-ready', flush=True)\n"  # spelt apart: the logged command line must not match
           "time.sleep(60)\n"]
  log_path = str(tmp_path / "child.log")
  reproduce.STOP.signal = None
  out = {}
  worker = threading.Thread(target=lambda: out.update(r=reproduce._child(child, log_path, dict(os.environ))))
  worker.start()
  deadline = time.time() + 30
  while "child-ready" not in (open(log_path).read() if os.path.exists(log_path) else "") and time.time() < deadline:
    time.sleep(0.05)
  try:
    reproduce.STOP.handle(signal.SIGTERM, None)
    worker.join(30)
    assert not worker.is_alive()
    assert out["r"][0] == 0 and marker.read_text() == "TERM"
    # A child asked for after the stop request does not start.
    assert reproduce._child([sys.executable, "-c", "raise SystemExit(3)"], log_path, dict(os.environ)) == (None, 0.0)
    assert not reproduce.STOP.children
  finally:
    reproduce.STOP.signal = None


@pytest.mark.slow  # two tiny runs and four study evaluations in subprocesses
def test_studies_tables_and_figures_come_from_their_evaluations(tmp_path):
  """bin/reproduce --quick --studies: every study's table and figure, with the numbers of the evaluations it
  made (pose noise, a node dropped: extra bin/evaluate passes of condconv; placements: condconv on one train
  view; interpolation: the test predictions against views.json's poses)."""
  import csv
  from flexloc_jax.lab.reproduce import studies
  out, data = str(tmp_path / "out"), str(tmp_path / "data")
  cmd = [sys.executable, os.path.join(ROOT, "bin", "reproduce"), "--size=tiny", "--seeds=1", "--steps=2",
         "--pretrain_steps=1", f"--out={out}", f"--data_root={data}", "--quick", "--studies", "--jobs=2",
         "--variants=condconv,condconv-views1,condconv-nodeid"]
  res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=2400)  # a loaded machine: ~15 min
  assert res.returncode == 0, res.stderr[-3000:]
  doc = json.load(open(os.path.join(out, "report.json")))
  text = open(os.path.join(out, "REPORT.md")).read()
  st = doc["studies"]
  run = os.path.join(out, "runs", "condconv-seed0")

  def headline(folder):
    ev = json.load(open(os.path.join(run if "/" not in folder else out, folder, "report.json")))
    s = ev["runs"][0]["estimators"][ev["headline"]]
    return ev, s["view_average_cm"], s["overall"]["r2"]

  _, base_cm, _ = headline("eval-test")
  for kind, folder, flag in (("position", "eval-test-posenoise5cm", "cm"), ("rotation", "eval-test-posenoise5deg", "deg")):
    ev, cm, r2 = headline(folder)
    assert ev["pose_noise"][flag] == 5.0 and ev["drop_node"] is None
    level = st["pose_noise"][kind]["condconv"]["levels"]["5"]
    assert level["cm"]["mean"] == pytest.approx(cm) and level["r2"]["mean"] == pytest.approx(r2)
    assert cm != base_cm  # the wrong poses changed the predictions
    assert f"{cm:.1f} (R² {r2:.2f})" in text
  ev, cm, r2 = headline("eval-test-dropnode0")
  assert ev["drop_node"] == 0
  assert st["node_drop"]["condconv"]["levels"]["0"]["cm"]["mean"] == pytest.approx(cm)
  assert f"{cm:.1f} (R² {r2:.2f})" in text
  _, one_cm, one_r2 = headline("runs/condconv-views1-seed0/eval-test")
  assert st["placements"]["condconv"]["1"]["average"]["mean"] == pytest.approx(one_cm)
  assert st["placements"]["condconv"]["all"]["average"]["mean"] == pytest.approx(base_cm)
  assert f"{one_cm:.1f} (R² {one_r2:.2f})" in text
  # Interpolation: distances from views.json, errors from predictions.csv.
  views = json.load(open(os.path.join(data, "views.json")))
  dist = studies.view_distances(views)
  assert st["interpolation"]["distance_m"] == pytest.approx({v: d for v, (d, _) in dist.items()})
  with open(os.path.join(run, "eval-test", "predictions.csv"), newline="") as fh:
    rows = [r for r in csv.DictReader(fh) if r["estimator"] == "frame"]
  for v, stats in st["interpolation"]["models"]["condconv"]["views"].items():
    assert stats["cm"]["mean"] == pytest.approx(np.mean([float(r["error_cm"]) for r in rows if r["view"] == v]))
  _, id_cm, id_r2 = headline("runs/condconv-nodeid-seed0/eval-test")
  assert st["identity"]["models"]["condconv-nodeid"]["average"]["mean"] == pytest.approx(id_cm)
  assert st["identity"]["models"]["condconv"]["average"]["mean"] == pytest.approx(base_cm)
  cfg = json.load(open(os.path.join(out, "runs", "condconv-nodeid-seed0", "config.json")))
  assert cfg["model"]["pose_input"] == "node_id"
  for section in ("pose error", "placements needed", "a node missing", "the pose as geometry or as node identity",
                  "interpolation against extrapolation"):
    assert f"## Beyond the paper: {section}" in text
  assert text.count("| Constant (train mean") >= 5 + 1  # every study table, and Table I
  for name in studies.FIGURES.values():
    assert f"]({name})" in text and os.path.getsize(os.path.join(out, name)) > 1000


def test_holdout_coverage_measures_the_distance_to_the_nearest_trained_position_of_the_same_view():
  from flexloc_jax.lab import holdout_coverage
  target = np.array([[0.0, 0.0], [10.0, 0.0], [3.0, 4.0], [100.0, 0.0], [0.0, 0.0], [50.0, 0.0]])
  view = np.array([0, 0, 0, 1, 1, 1])
  # View 0: frame 2 is 5 cm from frame 0; view 1: frame 5 is 50 cm from frame 4 (not view 0's frames).
  d = holdout_coverage.nearest_trained_cm(target, view, trained=np.array([0, 1, 4]), held=np.array([2, 5]))
  np.testing.assert_allclose(d, [5.0, 50.0])
