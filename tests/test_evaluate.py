"""bin/evaluate: metrics vs hand computations, coverage calibration, aggregation, and end to end runs."""
import csv
import json
import math
import os
import shutil
import subprocess
import sys

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

import tiny

from flexloc_jax import config as config_lib
from flexloc_jax.data.batch import POSE_KEYS, host_inputs
from flexloc_jax.eval import evaluate, metrics, runs
from flexloc_jax.eval.predict import jit_eval_step, modality_subsets, roll_poses

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUTPUTS = ("report.md", "report.json", "cdf.png", "cdf.csv", "predictions.csv", "summary.json", "trajectory.png")


# ------------------------------------------------------------------------------------------ metrics


def test_error_stats_match_a_hand_computation():
  target = np.zeros((4, 2))
  mean = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [-5.0, 12.0]])   # errors 0, 5, 10, 13
  cov = np.tile(np.eye(2), (4, 1, 1))
  cov[3] = [[4.0, 0.0], [0.0, 9.0]]
  s = metrics.error_stats(metrics.frame_metrics(mean, cov, target))
  assert s["frames"] == 4
  assert s["mean_cm"] == pytest.approx((0 + 5 + 10 + 13) / 4)
  assert s["std_cm"] == pytest.approx(math.sqrt(((0 - 7) ** 2 + (5 - 7) ** 2 + (10 - 7) ** 2 + (13 - 7) ** 2) / 4))
  assert s["median_cm"] == pytest.approx(7.5)
  assert s["p90_cm"] == pytest.approx(10 + 0.7 * 3)  # linear interpolation at rank 0.9 * 3 = 2.7
  # Mahalanobis^2: 0, 25, 100, 25/4 + 144/9 = 22.25; NLL = maha^2 / 2 + log(det) / 2 + log(2 pi).
  nll = [0.0, 12.5, 50.0, 22.25 / 2 + math.log(36.0) / 2]
  assert s["nll"] == pytest.approx(np.mean(nll) + math.log(2 * math.pi))
  assert s["coverage_1sigma"] == pytest.approx(0.25) and s["coverage_2sigma"] == pytest.approx(0.25)


def test_view_average_and_seed_aggregation():
  target = np.zeros((5, 2))
  mean = np.array([[1.0, 0], [3.0, 0], [0, 2.0], [0, 4.0], [0, 6.0]])
  cov = np.tile(np.eye(2), (5, 1, 1))
  view = np.array([0, 0, 1, 1, 1])
  s = metrics.per_view_stats(metrics.frame_metrics(mean, cov, target), view, ["a", "b"])
  assert s["views"]["a"]["mean_cm"] == pytest.approx(2.0) and s["views"]["b"]["mean_cm"] == pytest.approx(4.0)
  assert s["view_average_cm"] == pytest.approx(3.0)      # mean of the view means ...
  assert s["overall"]["mean_cm"] == pytest.approx(16 / 5)  # ... not of the pooled frames
  s2 = metrics.per_view_stats(metrics.frame_metrics(mean * 2, cov, target), view, ["a", "b"])
  agg = metrics.aggregate([s, s2])
  assert agg["views"]["a"]["mean_cm"]["mean"] == pytest.approx(3.0)
  assert agg["views"]["a"]["mean_cm"]["std"] == pytest.approx(math.sqrt(2.0))  # sample std of (2, 4)
  assert agg["view_average_cm"]["mean"] == pytest.approx(4.5)
  assert metrics.mean_std([7.0])["std"] is None


def test_coverage_is_calibrated_on_samples_from_the_predicted_gaussians():
  np.testing.assert_allclose(metrics.COVERAGE_CHI2, chi2.ppf(metrics.COVERAGE_P, 2), rtol=1e-9)
  np.testing.assert_allclose(metrics.COVERAGE_P, [0.682689492, 0.954499736], rtol=1e-8)
  rng = np.random.default_rng(0)
  f = 40_000
  a = rng.normal(size=(f, 2, 2)) * rng.uniform(1, 40, (f, 1, 1))
  cov = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(2)
  mean = rng.uniform(-200, 200, (f, 2))
  gt = mean + np.einsum("fij,fj->fi", np.linalg.cholesky(cov), rng.normal(size=(f, 2)))
  s = metrics.error_stats(metrics.frame_metrics(mean, cov, gt))
  assert s["coverage_1sigma"] == pytest.approx(0.6827, abs=0.01)
  assert s["coverage_2sigma"] == pytest.approx(0.9545, abs=0.005)
  # An over-confident model (covariance / 4) covers far less.
  s = metrics.error_stats(metrics.frame_metrics(mean, cov / 4, gt))
  assert s["coverage_1sigma"] < 0.35


def test_modality_subsets():
  names = [n for n, _ in modality_subsets(("camera", "depth", "audio", "radar"))]
  assert names == ["all", "camera only", "depth only", "audio only", "mmWave only", "all but camera"]
  keep = dict(modality_subsets(("camera", "depth", "audio", "radar")))
  np.testing.assert_array_equal(keep["all but camera"], [False, True, True, True])


def test_load_config_restores_tuples_and_defaults(tmp_path):
  cfg = config_lib.get_config("cln", "tiny")
  cfg.model.token_dim = 48
  saved = json.loads(cfg.to_json())
  del saved["model"]["kernel_size"]         # A key added after the run: keeps its default.
  saved["model"]["retired_field"] = 1       # A key removed since: ignored.
  (tmp_path / "config.json").write_text(json.dumps(saved))
  got = runs.load_config(str(tmp_path))
  assert got.model.token_dim == 48 and got.model.kernel_size == cfg.model.kernel_size
  assert isinstance(got.data.modalities, tuple) and isinstance(got.data.camera_hw, tuple)
  assert got.to_dict() == cfg.to_dict()


def _trajectory_frames(n_views, per_view=40, seed=0):
  """frames and estimates of `n_views` views for the trajectory plot: a loop with noisy predictions, 3 nodes."""
  from scipy.spatial.transform import Rotation
  rng = np.random.default_rng(seed)
  view, frame = np.repeat(np.arange(n_views), per_view), np.tile(np.arange(per_view), n_views)
  t = frame / per_view * 2 * np.pi
  target = np.stack([120 * np.cos(t), 90 * np.sin(t)], 1)
  mean = target + rng.normal(0, 15, target.shape)
  a = rng.normal(size=(len(view), 2, 2)) * 8
  cov = a @ np.swapaxes(a, 1, 2) + 30 * np.eye(2)
  rot = Rotation.from_rotvec(rng.uniform(-1.2, 1.2, (n_views * 3, 3))).as_matrix().reshape(n_views, 3, 3, 3)
  pos = np.stack([rng.uniform(-250, 250, (n_views, 3)), rng.uniform(60, 140, (n_views, 3)),
                  rng.uniform(-250, 250, (n_views, 3))], -1)
  frames = {"view": view, "frame": frame, "target": target, "node_rot": rot[view], "node_pos": pos[view]}
  return frames, {"frame": (mean, cov), "kalman": (target + rng.normal(0, 5, target.shape), cov / 4)}


@pytest.mark.parametrize("n_views", [5, 1])
def test_trajectory_plot_is_a_grid_of_every_view_with_the_ellipses_in_its_legend(n_views, tmp_path):
  from matplotlib import patches
  from matplotlib import pyplot as plt
  from flexloc_jax.eval import report
  frames, est = _trajectory_frames(n_views)
  names = [f"test{v:02d}" for v in range(n_views)]
  fig = report.trajectory_figure(frames, est, list(enumerate(names)), "condconv (cpu)")
  try:
    assert len(fig.axes) == n_views  # one panel per view, the grid's empty cells removed
    for ax, name in zip(fig.axes, names):
      assert ax.get_title().startswith(f"view {name}: 40 frames, mean error ")
      assert sum(isinstance(p, patches.Ellipse) for p in ax.patches) == 20  # every other frame of 40
      assert ax.get_xlim() == fig.axes[0].get_xlim()  # one scale for every panel
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels[:3] == ["ground truth", "prediction (frame)", "Kalman filter"] and "start" in labels
    (i,) = [k for k, text in enumerate(labels) if "(2σ) ellipse" in text]
    assert isinstance(legend.legend_handles[i], patches.Ellipse)
  finally:
    plt.close(fig)
  path = str(tmp_path / "trajectory.png")
  report.write_trajectories(path, frames, est, list(enumerate(names)), "condconv (cpu)")
  img = cv2.imread(path)
  assert img.shape[1] / img.shape[0] == pytest.approx(1.4 if n_views == 5 else 0.91, abs=0.05)  # 3 x 2, 1 x 1
  with pytest.raises(ValueError, match="view test09 \\(id 9\\) has no frames"):
    report.trajectory_figure(frames, est, [(9, "test09")], "x")


def _report_doc(coverage_1sigma: dict) -> dict:
  """A minimal report.json document with one estimator per entry of {estimator: 1-sigma coverage}."""
  ms = lambda x: {"mean": x, "std": None, "runs": 1}
  stats = lambda c: {**{k: ms(1.0) for k in ("mean_cm", "std_cm", "median_cm", "p90_cm", "r2", "nll", "frames")},
                     "coverage_1sigma": ms(c), "coverage_2sigma": ms(min(1.0, c + 0.3))}
  return {"variant": {"conditioning": "condconv", "size": "tiny"}, "split": "test", "data_root": "/d",
          "headline": "frame", "estimators": {e: e for e in coverage_1sigma}, "modalities": ["camera"],
          "kf_std_acc_cm_s2": 229.6 if "kalman" in coverage_1sigma else None,
          "runs": [{"label": "a", "seed": 0, "checkpoint": "best", "step": 2, "val_mean_dist_cm": 1.0}],
          "aggregate": {e: {"views": {"v": stats(c)}, "overall": stats(c), "view_average_cm": ms(1.0)}
                        for e, c in coverage_1sigma.items()},
          "availability": {"v": {"frames": 3, "frames_with_modality": {"camera": 3}, "frames_without_any_input": 0}},
          "modality_subsets": {"all": {"estimators": {e: {"view_average_cm": ms(1.0)} for e in coverage_1sigma},
                                       "frames_without_input": 0}},
          "definitions": {"coverage": "c"}}


def test_report_says_what_smoothing_does_to_coverage_and_names_kf_std_acc():
  from flexloc_jax.eval import report
  text = report.markdown(_report_doc({"frame": 0.61, "kalman": 0.25}))
  (note,) = [line for line in text.splitlines() if "--kf_std_acc" in line]
  assert note.startswith("**The Kalman filter lowers coverage.** 1σ coverage over all frames: 61.0% per frame")
  assert "25.0% with the filter" in note and "2σ: 91.0% / 55.0%" in note and "assumes, 230 cm/s² here)" in note
  assert "too small" in note
  # A filter about as calibrated as the frames: the numbers and the knob, no claim that it lowers coverage.
  (note,) = [line for line in report.markdown(_report_doc({"frame": 0.61, "kalman": 0.58})).splitlines()
             if "--kf_std_acc" in line]
  assert note.startswith("**Coverage with and without the Kalman filter.**") and "too small" not in note
  assert "kf_std_acc" not in report.markdown(_report_doc({"frame": 0.61}))  # no filter, no note


# ------------------------------------------------------------------------------------------ end to end


def _bin(name, *args, timeout=300):
  env = dict(os.environ, PYTHONPATH=ROOT)
  return subprocess.run([sys.executable, os.path.join(ROOT, "bin", name), *args], capture_output=True,
                        text=True, env=env, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def trained(tiny_root, tiny_run, tmp_path_factory):
  """(base dir, data root, two workdirs of the suite config): the session's trained run (seed 0), and seed 1's
  init variables saved as its best checkpoint (no training: the evaluation is under test)."""
  base = tmp_path_factory.mktemp("evaluate")
  cfg = tiny.make_config(tiny_root)
  cfg.seed = 1
  workdir = str(base / "condconv-s1")
  _init_workdir(workdir, cfg)
  return base, tiny_root, [tiny_run, workdir]


def _init_workdir(workdir, cfg):
  """A workdir holding `cfg`'s init variables (seed cfg.seed) as its best checkpoint: (model, variables)."""
  import jax
  from flexloc_jax import models
  from flexloc_jax.runtime import checkpointing
  model = models.build_model(cfg)
  variables = models.init_variables(model, jax.random.key(cfg.seed), cfg)
  os.makedirs(workdir)
  with open(os.path.join(workdir, "config.json"), "w") as fh:
    fh.write(cfg.to_json())
  ckpts = checkpointing.Checkpoints(workdir)
  ckpts.save(1, variables, {"step": np.int32(1)}, {}, {"step": 1}, best=True)
  ckpts.close()
  return model, variables


@pytest.mark.slow  # 20 s: every modality subset's eval program; the default tier has test_bin_evaluate_errors
def test_bin_evaluate_end_to_end(trained):
  base, data, workdirs = trained
  out = str(base / "eval")
  proc = _bin("evaluate", *[f"--workdir={w}" for w in workdirs], f"--out={out}", "--smooth")
  assert proc.returncode == 0, proc.stderr
  for name in OUTPUTS:
    assert os.path.getsize(os.path.join(out, name)) > 0, name
  for png in ("cdf.png", "trajectory.png"):
    img = cv2.imread(os.path.join(out, png))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
  assert img.shape[1] > 1.5 * img.shape[0]  # trajectory.png: the two test views side by side
  report = json.load(open(os.path.join(out, "report.json")))
  assert [r["seed"] for r in report["runs"]] == [0, 1]
  assert set(report["aggregate"]) == {"frame", "kalman"} and report["headline"] == "frame"
  agg = report["aggregate"]["frame"]
  assert set(agg["views"]) == {"test00", "test01"} and agg["overall"]["frames"]["mean"] == 48
  for key in ("mean_cm", "std_cm", "median_cm", "p90_cm", "nll", "coverage_1sigma", "coverage_2sigma"):
    assert np.isfinite(agg["overall"][key]["mean"]) and agg["overall"][key]["std"] is not None
  assert set(report["modality_subsets"]) == {"all", "camera only", "depth only", "audio only", "mmWave only",
                                             "all but camera"}
  avail = report["availability"]["test00"]
  assert avail["frames"] == 24 and set(avail["frames_with_modality"]) == {"camera", "depth", "audio", "radar"}
  # predictions.csv: every frame of each run and estimator; its errors give report.json's per-view means.
  rows = list(csv.DictReader(open(os.path.join(out, "predictions.csv"))))
  assert len(rows) == 2 * 2 * 48
  for run in report["runs"]:
    for view in ("test00", "test01"):
      err = [float(r["error_cm"]) for r in rows
             if r["run"] == run["label"] and r["estimator"] == "frame" and r["view"] == view]
      pred = np.array([[float(r[k]) for k in ("pred_x_cm", "pred_z_cm", "gt_x_cm", "gt_z_cm")] for r in rows
                       if r["run"] == run["label"] and r["estimator"] == "frame" and r["view"] == view])
      np.testing.assert_allclose(err, np.linalg.norm(pred[:, :2] - pred[:, 2:], axis=1), atol=2e-3)
      assert np.mean(err) == pytest.approx(run["estimators"]["frame"]["views"][view]["mean_cm"], abs=1e-3)
  cdf = list(csv.DictReader(open(os.path.join(out, "cdf.csv"))))
  assert len(cdf) == 2 * 2 * 48 and float(cdf[47]["cdf"]) == pytest.approx(1.0)
  md = open(os.path.join(out, "report.md")).read()
  assert "| test00 | test01 | average |" in md and "Modality subsets" in md
  assert report["smooth"] and report["kf_std_acc_cm_s2"] == pytest.approx(1 / 0.066 ** 2)
  assert "with the filter (`kalman`)" in md and "`--kf_std_acc` (the car's acceleration std" in md  # --smooth
  # summary.json: the same MAC count as bin/summary for the same config, and the overhead arithmetic.
  summary = json.load(open(os.path.join(out, "summary.json")))
  proc = _bin("summary", "--config=configs/condconv.py:tiny", "--config.model.image_backbone=cnn")
  assert proc.returncode == 0, proc.stderr
  printed = json.loads(proc.stdout)
  assert summary["variant"]["macs_per_sample"] == printed["macs_per_sample"]
  assert summary["variant"]["params"] == printed["params"]
  assert summary["variant"]["conditioning_params"] == printed["conditioning_params"] > 0
  assert summary["unconditioned"]["conditioning"] == "none"
  assert summary["overhead"]["extra_params"] == summary["variant"]["params"] - summary["unconditioned"]["params"]
  # --nosubsets: all modalities only, the same numbers.
  quick = evaluate.evaluate(workdirs, out_dir=str(base / "eval-nosubsets"), with_summary=False, subsets=False,
                            trajectory_view="test01")
  assert list(quick["modality_subsets"]) == ["all"]
  img = cv2.imread(str(base / "eval-nosubsets" / "trajectory.png"))
  assert img.shape[1] < img.shape[0]  # --trajectory_view: that view alone
  assert not quick["smooth"] and "kf_std_acc" not in open(base / "eval-nosubsets" / "report.md").read()
  assert quick["aggregate"]["frame"]["views"] == report["aggregate"]["frame"]["views"]


def _one_line_error(proc, *needles):
  assert proc.returncode != 0
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
  for needle in needles:
    assert needle in lines[0], lines[0]


def test_bin_evaluate_errors(trained, tmp_path):
  base, data, workdirs = trained
  # The binary: one line, non-zero exit (the other cases raise the same way inside evaluate()).
  _one_line_error(_bin("evaluate", f"--workdir={workdirs[0]}", "--split=holdout"), "--split=holdout", "unknown split")
  empty = tmp_path / "empty"
  empty.mkdir()
  shutil.copy(os.path.join(workdirs[0], "config.json"), empty / "config.json")
  _one_line_error(_bin("evaluate", f"--workdir={empty}"), "no checkpoint")
  with pytest.raises(FileNotFoundError, match="no such directory"):
    evaluate.evaluate([str(tmp_path / "absent")])
  with pytest.raises(FileNotFoundError, match="config.json: missing"):
    evaluate.evaluate([str(tmp_path)])
  # A config that does not match the checkpoint: other widths, or another conditioning.
  for key, value, needle in (("token_dim", 16, "shape"), ("conditioning", "none", "the config's model lacks")):
    bad = tmp_path / f"bad-{key}"
    shutil.copytree(workdirs[0], bad, ignore=shutil.ignore_patterns("eval"))
    cfg = json.load(open(bad / "config.json"))
    cfg["model"][key] = value
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=needle):
      evaluate.evaluate([str(bad)])
  # Workdirs of different variants are not aggregated.
  loaded = [runs.load_run(workdirs[0]), runs.load_run(workdirs[1])]
  loaded[1].config.model.num_kernels = 5
  with pytest.raises(ValueError, match="config.model.num_kernels = 5 differs"):
    runs.check_same_variant(loaded)


def _untrained_late_workdir(workdir, data):
  """A late-fusion workdir holding its init variables as the best checkpoint (no training: fast)."""
  cfg = config_lib.get_config("late", "tiny")
  cfg.data.root = data
  cfg.model.image_backbone = "cnn"  # the evaluation is under test: the SmallCNN compiles fast
  model, variables = _init_workdir(workdir, cfg)
  return cfg, model, variables


def test_a_model_without_batch_stats_restores_from_its_train_state(tmp_path):
  """CLN with layer-norm SmallCNN image backbones has no BatchNorm at all; the trainer checkpoints its state
  with an empty batch_stats, and bin/evaluate's restore template must have the same structure (it once lacked
  the key, and every cpu CLN run failed to evaluate)."""
  import jax
  from flexloc_jax import models
  from flexloc_jax.runtime import checkpointing
  from flexloc_jax.train.state import TrainState
  cfg = config_lib.get_config("cln", "tiny")
  cfg.model.image_backbone, cfg.model.cnn_norm = "cnn", "layer"
  model = models.build_model(cfg)
  variables = models.init_variables(model, jax.random.key(0), cfg)
  assert variables["batch_stats"] == {}
  state = TrainState(np.int32(1), variables["params"], variables["batch_stats"], {})
  workdir = str(tmp_path / "cln-cnn")
  os.makedirs(workdir)
  with open(os.path.join(workdir, "config.json"), "w") as fh:
    fh.write(cfg.to_json())
  ckpts = checkpointing.Checkpoints(workdir)
  ckpts.save(1, state.model_variables(), {"step": np.int32(1)}, {}, {"step": 1}, best=True)
  ckpts.close()
  run = runs.load_run(workdir)
  assert run.step == 1 and run.variables["batch_stats"] == {}
  for x, y in zip(jax.tree.leaves(run.variables["params"]), jax.tree.leaves(variables["params"])):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow  # 11 s: late fusion's eval programs; its filter is tests/test_kalman.py's
def test_late_fusion_evaluates_with_its_kalman_filter(trained):
  """The late-fusion baseline goes through the same evaluation; its headline is the Kalman filter."""
  from flexloc_jax.train import trainer
  base, data, _ = trained
  workdir = str(base / "late-init")
  cfg, model, variables = _untrained_late_workdir(workdir, data)
  doc = evaluate.evaluate([workdir], with_summary=False)
  out = os.path.join(workdir, "eval")
  for name in OUTPUTS:
    if name != "summary.json":
      assert os.path.getsize(os.path.join(out, name)) > 0, name
  assert cv2.imread(os.path.join(out, "trajectory.png")) is not None
  assert doc["headline"] == "kalman" and set(doc["aggregate"]) == {"frame", "kalman"}
  assert doc["variant"]["conditioning"] == "late"
  # Each (node, modality) observer alone: every modality, one entry per node, and its table in report.md.
  assert list(doc["observers"]) == list(cfg.data.modalities)
  assert all(len(o["nodes"]) == cfg.data.num_nodes for o in doc["observers"].values())
  assert "## Each observer alone" in open(os.path.join(out, "report.md")).read()
  # bin/train's final stage gives the same numbers.
  test = trainer.open_splits(cfg, data, ("test",))["test"]
  results = evaluate.test_checkpoint(model, cfg, workdir, test, variables, jit_eval_step(model), None)
  run = doc["runs"][0]["estimators"]
  assert run["frame"]["view_average_cm"] == pytest.approx(np.mean(list(results["test_per_view"].values())), rel=1e-5)
  assert run["kalman"]["view_average_cm"] == pytest.approx(
      np.mean(list(results["test_kalman_per_view"].values())), rel=1e-5)
  # Its observers weighted on val (bin/evaluate --calibrate, as bin/train does): the evaluation and the trainer's
  # test pass apply the same weights, and give the same numbers again.
  cal = evaluate.calibrate_workdir(workdir)
  assert os.path.exists(os.path.join(workdir, "calibration.json")) and cal["step"] == doc["runs"][0]["step"]
  weighted = evaluate.evaluate([workdir], with_summary=False, subsets=False)
  assert weighted["runs"][0]["calibration"] == cal
  val = trainer.open_splits(cfg, data, ("val",))["val"]
  results = evaluate.test_checkpoint(model, cfg, workdir, test, variables, jit_eval_step(model), None, val_split=val,
                                     step_for=lambda c: jit_eval_step(model, calibration=c))
  run = weighted["runs"][0]["estimators"]
  for key, name in (("test_per_view", "frame"), ("test_kalman_per_view", "kalman")):
    assert run[name]["view_average_cm"] == pytest.approx(np.mean(list(results[key].values())), rel=1e-5)


@pytest.mark.slow
def test_late_fusion_trains_and_evaluates(tiny_root, tmp_path):
  """configs/late.py through bin/train's function (with pretraining) and the same evaluation."""
  from flexloc_jax.train import trainer
  base, data = tmp_path, tiny_root
  cfg = config_lib.get_config("late", "tiny")
  cfg.data.root = data
  cfg.train.num_steps = 2
  cfg.train.eval_every = 2
  cfg.pretrain.steps = 2
  workdir = str(base / "late")
  results = trainer.train_and_evaluate(cfg, workdir)
  assert np.isfinite(results["test"]["mean_dist_cm"]) and np.isfinite(results["test_kalman"]["mean_dist_cm"])
  with open(os.path.join(workdir, "calibration.json")) as fh:  # the observers' weights, fitted on val
    assert json.load(fh)["step"] == results["best_step"]
  doc = evaluate.evaluate([workdir], with_summary=False)
  assert doc["runs"][0]["calibration"]["step"] == results["best_step"]
  out = os.path.join(workdir, "eval")
  for name in OUTPUTS:
    if name != "summary.json":
      assert os.path.getsize(os.path.join(out, name)) > 0, name
  assert doc["headline"] == "kalman" and set(doc["aggregate"]) == {"frame", "kalman"}
  assert doc["runs"][0]["estimators"]["frame"]["view_average_cm"] == pytest.approx(
      np.mean(list(results["test_per_view"].values())), rel=1e-4)
  assert doc["runs"][0]["estimators"]["kalman"]["view_average_cm"] == pytest.approx(
      np.mean(list(results["test_kalman_per_view"].values())), rel=1e-4)
  assert cv2.imread(os.path.join(out, "trajectory.png")) is not None


def _to_device(batch):
  return {k: jnp.asarray(v) for k, v in host_inputs(batch).items()}


def test_rolled_poses_change_only_what_the_pose_conditions(tiny_root):
  """--pose=rolled gives node i the pose of node i+1 (numpy roll over the node axis) and nothing else; the
  unconditioned model's outputs are bit-identical under it, a pose-conditioned model's are not."""
  import jax
  from flexloc_jax import models
  data = tiny_root
  cfg = tiny.make_config(data)  # the suite config: its eval program is the session's
  split = runs.open_eval_split(cfg, "test")
  batch = split.get(np.arange(8))
  rolled = roll_poses(batch)
  n = batch["pose7"].shape[1]
  assert n == 3
  for k in POSE_KEYS:
    for i in range(n):
      np.testing.assert_array_equal(rolled[k][:, i], batch[k][:, (i + 1) % n])
  for k in set(batch) - set(POSE_KEYS):
    np.testing.assert_array_equal(rolled[k], batch[k])
  with pytest.raises(ValueError, match="at least 2"):
    roll_poses({k: v[:, :1] for k, v in batch.items() if k in POSE_KEYS})
  keep = np.ones(4, bool)
  for cond, same in (("none", True), ("condconv", False)):
    cfg.model.conditioning = cond
    model = models.build_model(cfg)
    variables = models.init_variables(model, jax.random.key(0), cfg)
    fn = jit_eval_step(model)
    a = fn(variables, _to_device(batch), keep)["mean"]
    b = fn(variables, _to_device(rolled), keep)["mean"]
    assert np.array_equal(np.asarray(a), np.asarray(b)) == same, cond
  with pytest.raises(ValueError, match="--pose=wrong"):
    evaluate.evaluate([data], pose="wrong")
