"""Evaluation of trained workdirs on held-out views: `bin/evaluate --workdir=DIR [--workdir=DIR2 ...]`, and the
trainer's final test (`test_checkpoint`), through the same prediction pass and metrics.

  >>> evaluate.evaluate(["runs/condconv-s0", "runs/condconv-s1"], out_dir="runs/eval-condconv", smooth=True)

Stages:
  1. runs: each workdir's config and model variables (eval/runs.py). All runs must be the same variant (seeds
     may differ);
  2. predictions: every frame of every view of the split, all modalities present (the data's availability
     mask only), and again for each modality subset (masking `modality_mask`; eval/predict.py);
  3. estimators per run: `frame` (the model's per-frame global Gaussian; for late fusion the static product of
     its observers) and `kalman` (eval/kalman.py, per view, over the model's observations: always for a model
     whose headline it is, the late-fusion baseline; with `smooth` for the others too);
  4. metrics per view and overall, aggregated as mean +- std over runs (seeds), like the paper's Table I
     (eval/metrics.py);
  5. outputs in `out_dir` (default `<first workdir>/eval`, or `eval-<modes>` for another split, rolled poses,
     the latest checkpoint or smoothing: `default_out_dir`): report.md (with the filter's coverage beside the
     per-frame one when it has both), report.json, cdf.png, cdf.csv, predictions.csv, summary.json,
     trajectory.png (one panel per view; eval/report.py).

Unlike the reference's scripts (docs/DATA.md, "Reference evaluation scripts") every frame counts (no skipped
batch of one), there is no frame offset between prediction and truth, the distance is Euclidean (not
sqrt(MSE)), outputs are overwritten (not appended), and the Kalman filter restarts per view.

Shape letters: F frames of the split, K observers per frame.
"""
from __future__ import annotations

import json
import os
from typing import Optional, Sequence

import numpy as np

from flexloc_jax import pose_noise
from flexloc_jax.eval import calibration, kalman, metrics, report
from flexloc_jax.eval.predict import POSES, jit_eval_step, modality_subsets, predict
from flexloc_jax.data.subsets import train_view_frames
from flexloc_jax.eval.runs import CHECKPOINTS, EVAL_SPLITS, Run, check_same_variant, load_run, open_eval_split
from flexloc_jax.runtime import checkpointing, sharding
from flexloc_jax.runtime.log import log


def estimates(model, frames: dict, out: dict, smooth: bool, std_acc: float) -> dict:
  """{estimator: (mean (F, 2), cov (F, 2, 2))} of one run and one modality subset: the per-frame Gaussian,
  and a Kalman filter over the model's observations when it is the model's headline or `smooth`."""
  est = {"frame": (out["mean"].astype(np.float64), out["cov"].astype(np.float64))}
  if model.HEADLINE == "kalman" or smooth:
    m, c = kalman.filter_by_view(out["obs_mean"], out["obs_cov"], out["obs_mask"], frames["view"],
                                 frames["frame"], frames["timestamp"], std_acc)
    est["kalman"] = (m.astype(np.float64), c.astype(np.float64))
  return est


def _evaluate_run(run: Run, split_data, subsets, batch_size: int, pose: str, smooth: bool, std_acc: float,
                  pose_error=None, dropped_node=None):
  """One run over every subset -> (frames, {subset: {estimator: per_view_stats}}, {subset: frames without
  input}, the 'all' subset's estimates). `pose_error` / `dropped_node`: as `predict.predict`'s."""
  if run.calibration is not None and abs(run.calibration["std_acc_cm_s2"] - std_acc) > 1e-6 * std_acc:
    log(f"evaluate: {run.workdir}: its observer weights were fitted for the filter's std_acc "
        f"{run.calibration['std_acc_cm_s2']:.1f} cm/s^2, evaluated at {std_acc:.1f}")
  frames, outs = predict(jit_eval_step(run.model, calibration=run.calibration), run.variables, split_data,
                         batch_size, subsets=subsets,
                         pose=pose, pose_error=pose_error, dropped_node=dropped_node)
  stats, no_input, est_all = {}, {}, None
  for name, _ in subsets:
    est = estimates(run.model, frames, outs[name], smooth, std_acc)
    stats[name] = {e: metrics.per_view_stats(metrics.frame_metrics(m, c, frames["target"]), frames["view"],
                                             split_data.view_names) for e, (m, c) in est.items()}
    no_input[name] = int((~outs[name]["has_input"]).sum())
    if name == "all":
      est_all = est
  observers = metrics.observer_errors(outs["all"]["obs_mean"], outs["all"]["obs_mask"], frames["target"],
                                      tuple(run.config.data.modalities))
  return frames, stats, no_input, est_all, observers


def _run_label(run: Run, runs: Sequence[Run]) -> str:
  names = [os.path.basename(r.workdir.rstrip("/")) for r in runs]
  name = os.path.basename(run.workdir.rstrip("/"))
  return name if names.count(name) == 1 else f"{name}#{[r is run for r in runs].index(True)}"


def _document(runs, run_docs, subset_stats, subset_no_input, subsets, split, split_data, pose, smooth,
              std_acc) -> dict:
  """report.json's document from the per-run results."""
  config, model = runs[0].config, runs[0].model
  modalities = tuple(config.data.modalities)
  per_run_stats = [r["stats"] for r in run_docs]
  estimator_names = list(per_run_stats[0])
  estimators_doc = {"frame": model.FRAME_ESTIMATOR}
  if "kalman" in estimator_names:
    estimators_doc["kalman"] = f"{model.KALMAN_ESTIMATOR}, per view, causal, std_acc {std_acc:.1f} cm/s^2"
  mean_std = metrics.mean_std
  return {
      "split": split,
      "pose": pose,
      "smooth": bool(smooth),
      # The Kalman filter's acceleration noise (--kf_std_acc): what sets its covariance, so its coverage.
      "kf_std_acc_cm_s2": float(std_acc) if "kalman" in estimator_names else None,
      "data_root": os.path.dirname(split_data.meta["split_dir"]),
      "variant": {"conditioning": report.variant_label(config), "size": config.size},
      "modalities": list(modalities),
      "headline": model.HEADLINE,
      "estimators": estimators_doc,
      "runs": [{"label": r["label"], "workdir": r["run"].workdir, "seed": r["seed"], "step": r["step"],
                "checkpoint": r["checkpoint"], "val_mean_dist_cm": r["val"], "estimators": r["stats"],
                **({"calibration": r["run"].calibration} if calibration.needs_calibration(model) else {})}
               for r in run_docs],
      "aggregate": {e: metrics.aggregate([s[e] for s in per_run_stats]) for e in estimator_names},
      "modality_subsets": {
          name: {"modalities": [m for m, k in zip(modalities, keep) if k],
                 "frames_without_input": subset_no_input[name],
                 "estimators": {e: {"view_average_cm": mean_std([s[e]["view_average_cm"] for s in subset_stats[name]]),
                                    "views": {v: mean_std([s[e]["views"][v]["mean_cm"] for s in subset_stats[name]])
                                              for v in subset_stats[name][0][e]["views"]}}
                                for e in estimator_names}}
          for name, keep in subsets},
      "availability": metrics.availability(run_docs[0]["frames"], modalities, split_data.view_names),
      "definitions": {
          "coverage": metrics.COVERAGE_DEFINITION,
          "error": "Euclidean distance between predicted and true (x, z), cm; std_cm is the std over frames",
          "view_average_cm": "mean of the per-view mean errors (the paper's average column)",
          "seeds": "mean and sample std (ddof 1) over runs; std null with one run",
          "nll": "mean over frames of -log N(gt; mean, cov), 2-D, including log(2 pi); cm units",
      },
  }


def evaluate(workdirs: Sequence[str], out_dir: Optional[str] = None, split: str = "test", smooth: bool = False,
             data_root: Optional[str] = None, std_acc: float = kalman.DEFAULT_STD_ACC_CM_S2,
             trajectory_view: Optional[str] = None, batch_size: Optional[int] = None,
             with_summary: bool = True, pose: str = "true", subsets: bool = True, checkpoint: str = "best",
             cache_dir: Optional[str] = None, pose_noise_cm: float = 0.0, pose_noise_deg: float = 0.0,
             pose_noise_seed: int = 0, drop_node: Optional[int] = None) -> dict:
  """Evaluates the workdirs (seeds of one variant) on `split`; writes the outputs; returns report.json's dict.
  `pose="rolled"` gives each node the next node's pose (`predict.roll_poses`): how much the model relies on it.
  `subsets=False` evaluates all modalities only, not also each modality subset (`modality_subsets`).
  `checkpoint`: each workdir's 'best' (else latest) or 'latest' checkpoint; a workdir still being trained
  is read consistently (checkpointing.read_model). `cache_dir`: where the split's preprocessing cache is
  (default the run's data.cache_dir, else `<data root>/.cache`).
  `pose_noise_cm` / `pose_noise_deg`: the poses the model is given are off by Gaussian noise of these standard
  deviations (per axis; one draw per view and node from `pose_noise_seed`, the same for every run: flexloc_jax/
  pose_noise.py), to measure how exact a pose the model needs. `drop_node`: node K's sensors masked at test
  time (`predict.drop_node`): a node missing."""
  if not workdirs:
    raise ValueError("--workdir: give at least one workdir")
  if pose not in POSES:
    raise ValueError(f"--pose={pose}: expected one of {', '.join(POSES)}")
  if split not in EVAL_SPLITS:
    raise ValueError(f"--split={split}: unknown split; expected one of {', '.join(EVAL_SPLITS)}")
  if checkpoint not in CHECKPOINTS:
    raise ValueError(f"--checkpoint={checkpoint}: expected one of {', '.join(CHECKPOINTS)}")
  if batch_size is not None and (isinstance(batch_size, bool) or int(batch_size) != batch_size or batch_size < 1):
    raise ValueError(f"--batch_size: expected an integer >= 1 (or no flag: config.train.eval_batch_size), "
                     f"got {batch_size}")
  pose_noise.check_noise(pose_noise_cm, pose_noise_deg)
  if drop_node is not None and (isinstance(drop_node, bool) or int(drop_node) != drop_node):
    raise ValueError(f"--drop_node={drop_node}: expected a node index (an integer)")
  # 1. Runs.
  runs = [load_run(w, checkpoint) for w in workdirs]
  check_same_variant(runs)
  config = runs[0].config
  num_nodes = int(config.data.num_nodes)
  if drop_node is not None and not 0 <= drop_node < num_nodes:
    raise ValueError(f"--drop_node={drop_node}: out of range; expected a node index 0..{num_nodes - 1}")
  out_dir = os.path.abspath(out_dir or default_out_dir(runs[0].workdir, split, pose, checkpoint, smooth,
                                                       pose_noise_cm, pose_noise_deg, drop_node))
  split_data = open_eval_split(config, split, data_root, cache_dir)
  view_names = split_data.view_names
  if trajectory_view is not None and trajectory_view not in view_names:
    raise ValueError(f"--trajectory_view={trajectory_view}: not a view of {split} ({', '.join(view_names)})")
  all_subsets = modality_subsets(tuple(config.data.modalities))
  subsets = all_subsets if subsets else all_subsets[:1]
  bs = int(config.train.eval_batch_size if batch_size is None else batch_size)
  noisy = bool(pose_noise_cm or pose_noise_deg)
  pose_error = (pose_noise.draw_view_noise(pose_noise_seed, len(view_names), num_nodes, pose_noise_cm,
                                           pose_noise_deg) if noisy else None)

  # 2-4. Predictions, estimators, metrics.
  run_docs, subset_stats, subset_no_input = [], {name: [] for name, _ in subsets}, {}
  for run in runs:
    log(f"evaluate: {run.workdir} (step {run.step}) on {split}: {len(split_data)} frames, "
        f"{len(subsets)} modality subsets" + (", poses rolled" if pose == "rolled" else "") +
        (f", pose noise {pose_noise_cm:g} cm / {pose_noise_deg:g} deg (seed {pose_noise_seed})" if noisy else "") +
        (f", node {drop_node} dropped" if drop_node is not None else ""))
    frames, stats, subset_no_input, est, observers = _evaluate_run(run, split_data, subsets, bs, pose, smooth,
                                                                   std_acc, pose_error, drop_node)
    for name, _ in subsets:
      subset_stats[name].append(stats[name])
    val = (run.meta.get("val") or {}).get("mean_dist_cm")
    run_docs.append({"run": run, "frames": frames, "est": est, "label": _run_label(run, runs), "seed": run.seed,
                     "step": run.step, "checkpoint": run.checkpoint, "val": val, "stats": stats["all"],
                     "observers": observers})
    log(f"evaluate: {run_docs[-1]['label']}: " + ", ".join(
        f"{e} {s['view_average_cm']:.2f} cm" for e, s in stats["all"].items()))
  doc = _document(runs, run_docs, subset_stats, subset_no_input, subsets, split, split_data, pose, smooth,
                  std_acc)
  doc["constant"] = constant_baseline(config, data_root, run_docs[0]["frames"], view_names, cache_dir)
  doc["definitions"]["constant"] = ("the best constant fitted on train: every frame predicted at the mean (x, z) "
                                    "of the frames the first run trained on, with their covariance")
  doc["definitions"]["r2"] = metrics.R2_DEFINITION
  doc["pose_noise"] = {"cm": float(pose_noise_cm), "deg": float(pose_noise_deg), "seed": int(pose_noise_seed)}
  doc["drop_node"] = None if drop_node is None else int(drop_node)
  if noisy:
    doc["pose_noise"]["drawn"] = {  # the draws this evaluation used, per view: what the error is read against
        v: {"offset_cm": float(np.mean(np.linalg.norm(pose_error[0][i], axis=-1))),
            "angle_deg": float(np.rad2deg(np.mean(np.linalg.norm(pose_error[1][i], axis=-1))))}
        for i, v in enumerate(view_names)}
  doc["definitions"]["pose_noise"] = (
      "poses given to the model off by Gaussian noise: node position + N(0, cm^2) per axis, rotation "
      "exp([w]x) R with w ~ N(0, (deg)^2) per axis; one draw per (view, node); drawn: each view's mean over "
      "nodes of |offset| and of the error angle |w|")
  doc["definitions"]["drop_node"] = "that node's sensors masked (modality_mask False) for every frame"
  if all(r["observers"] for r in run_docs):  # late fusion: what each (node, modality) head does alone
    doc["observers"] = {m: {"nodes": [metrics.mean_std([r["observers"][m]["nodes"][n] for r in run_docs])
                                      for n in range(num_nodes)],
                            "mean_cm": metrics.mean_std([r["observers"][m]["mean_cm"] for r in run_docs])}
                        for m in config.data.modalities}
    doc["definitions"]["observers"] = ("each (node, modality) observer alone: the mean Euclidean error (cm) of its "
                                       "global mean over the frames where it is available, all modalities given")

  # 5. Outputs.
  os.makedirs(out_dir, exist_ok=True)
  if with_summary:
    log("evaluate: model summary (params, MACs) of the variant and of the unconditioned model")
    doc["summary"] = report.model_summary(config)
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
      json.dump(doc["summary"], fh, indent=2)
  report.write_outputs(out_dir, doc, run_docs, view_names, trajectory_view)
  agg = doc["aggregate"][doc["headline"]]
  log(f"evaluate: {doc['headline']}: view average {report.fmt(agg['view_average_cm'])} cm; per view " +
      ", ".join(f"{v} {report.fmt(s['mean_cm'])}" for v, s in agg["views"].items()) + f"; outputs in {out_dir}")
  return doc


def default_out_dir(workdir: str, split: str = "test", pose: str = "true", checkpoint: str = "best",
                    smooth: bool = False, pose_noise_cm: float = 0.0, pose_noise_deg: float = 0.0,
                    drop_node: Optional[int] = None) -> str:
  """Where an evaluation goes without --out: `<workdir>/eval` for the default one (the test split, true poses,
  the best checkpoint, no smoothing: bin/train's closing report), else `<workdir>/eval-<modes>`, one part per
  choice that differs, in this order: the split, 'rolled', 'latest', 'smooth', `eval_modes` (pose noise, a
  dropped node) (`eval-rolled`, `eval-val-smooth`, `eval-posenoise5cm`, `eval-dropnode1`); so that another
  evaluation never overwrites the default report."""
  modes = ([split] if split != "test" else []) + (["rolled"] if pose == "rolled" else []) + (
      ["latest"] if checkpoint == "latest" else []) + (["smooth"] if smooth else []) + eval_modes(
          pose_noise_cm, pose_noise_deg, drop_node)
  return os.path.join(workdir, "-".join(["eval"] + modes))


def eval_modes(pose_noise_cm: float = 0.0, pose_noise_deg: float = 0.0, drop_node: Optional[int] = None) -> list:
  """The folder-name parts of the pose-error and node-drop choices: 'posenoise<g>cm', 'posenoise<g>deg',
  'dropnode<k>' (none for the defaults); bin/reproduce's studies name their evaluations with them."""
  return ([f"posenoise{pose_noise_cm:g}cm"] if pose_noise_cm else []) + (
      [f"posenoise{pose_noise_deg:g}deg"] if pose_noise_deg else []) + (
      [f"dropnode{int(drop_node)}"] if drop_node is not None else [])


def constant_baseline(config, data_root: Optional[str], frames: dict, view_names,
                      cache_dir: Optional[str] = None) -> dict:
  """metrics.aggregate of the constant prediction (metrics.constant_prediction, fitted on the frames the run
  trained on) on `frames`: the row every error table is read against."""
  train = open_eval_split(config, "train", data_root, cache_dir)
  trained = train_view_frames(config, train)[0]
  target = np.asarray(train.arrays["target"][:])[trained]
  mean, cov = metrics.constant_prediction(target, len(frames["target"]))
  stats = metrics.per_view_stats(metrics.frame_metrics(mean, cov, frames["target"]), frames["view"], view_names)
  return metrics.aggregate([stats])


def fit_calibration(model, config, workdir: str, variables, step: int, val_split, eval_step, mesh=None) -> dict:
  """Fits late fusion's observer weights (eval/calibration.py) on the uncalibrated `eval_step`'s predictions of
  `val_split`, writes `<workdir>/calibration.json` for checkpoint `step` (process 0) and returns them as
  `Run.calibration`."""
  frames, outs = predict(eval_step, variables, val_split, int(config.train.eval_batch_size), mesh=mesh)
  modalities = tuple(config.data.modalities)
  doc = calibration.fit(frames, outs["all"], modalities)
  if sharding.is_primary():
    calibration.write(workdir, doc, step)
  before, after = doc["val"]["before"], doc["val"]["after"]
  log(f"calibration (checkpoint step {step}, {doc['val_frames']} val frames): observer covariance factors " +
      ", ".join(f"{m} {x:.3g}" for m, x in doc["observer_cov_scale"].items()) +
      f", filter x{doc['kalman_obs_cov_scale']:.3g}; val per frame {before['frame']['mean_cm']:.2f} -> "
      f"{after['frame']['mean_cm']:.2f} cm, Kalman {before['kalman']['mean_cm']:.2f} -> "
      f"{after['kalman']['mean_cm']:.2f} cm (1-sigma coverage {100 * before['kalman']['coverage_1sigma']:.0f}% -> "
      f"{100 * after['kalman']['coverage_1sigma']:.0f}%)")
  return calibration.loaded(doc, modalities, step)


def calibrate_workdir(workdir: str, data_root: Optional[str] = None, cache_dir: Optional[str] = None,
                      checkpoint: str = "best") -> dict:
  """bin/evaluate --calibrate: fits a late-fusion workdir's observer weights on its val views for its `checkpoint`
  and writes calibration.json (what bin/train does after training)."""
  run = load_run(workdir, checkpoint)
  if not calibration.needs_calibration(run.model):
    raise ValueError(f"--calibrate: {run.workdir} is a {report.variant_label(run.config)} model, whose one "
                     "per-frame Gaussian needs no observer weights; only late fusion's observers are calibrated")
  val = open_eval_split(run.config, "val", data_root, cache_dir)
  return fit_calibration(run.model, run.config, run.workdir, run.variables, run.step, val, jit_eval_step(run.model))


def test_checkpoint(model, config, workdir: str, split, template_variables, eval_step, mesh, val_split=None,
                    step_for=None) -> dict:
  """bin/train's final stage: the best (else latest) checkpoint on the test split -> results.json entries.

  Keys `best_step`, `test` (mean_dist_cm, median_dist_cm, median_mse, frames), `test_per_view` (mean error per
  view, cm) of the per-frame estimate, `test_availability` (per view: frames, and frames with each modality on
  any node / per node, as bin/evaluate's report); for a model whose headline is its Kalman filter (late
  fusion) also `test_kalman` and `test_kalman_per_view`. Empty when there is no checkpoint.
  `template_variables` fixes the structure and the shardings to restore into; `eval_step` is the trainer's
  (`jit_eval_step` over `mesh`), so every process gets every prediction. A late-fusion model's observer weights
  are fitted on `val_split` first (`fit_calibration`), and the test uses `step_for(calibration)`, the
  trainer's eval step with them applied.
  """
  try:
    variables, meta, step = checkpointing.restore_model(workdir, template_variables)
  except FileNotFoundError:
    return {}
  if calibration.needs_calibration(model) and val_split is not None and step_for is not None:
    eval_step = step_for(fit_calibration(model, config, workdir, variables, step, val_split, eval_step, mesh))
  frames, outs = predict(eval_step, variables, split, int(config.train.eval_batch_size), mesh=mesh)
  est = estimates(model, frames, outs["all"], False, kalman.DEFAULT_STD_ACC_CM_S2)
  results = {"best_step": int(step)}
  for name, (mean, _) in est.items():
    key = "test" if name == "frame" else f"test_{name}"
    results[key] = metrics.distance_metrics(mean, frames["target"])
    results[f"{key}_per_view"] = metrics.per_view_distance(mean, frames["target"], frames["view"], split.view_names)
  # Missing sensors are masked, not zero-filled data: say how many frames each view had per modality.
  results["test_availability"] = metrics.availability(frames, tuple(config.data.modalities), split.view_names)
  log(f"test (checkpoint step {step}): mean {results['test']['mean_dist_cm']:.2f} cm over "
      f"{results['test']['frames']} frames; per view " +
      ", ".join(f"{k} {v:.1f}" for k, v in results["test_per_view"].items()) +
      (f"; Kalman {results['test_kalman']['mean_dist_cm']:.2f} cm" if "test_kalman" in results else ""))
  return results
