"""bin/predict: a trained model run over a recording of sensor nodes, placed where they stand.

  doc = predict_recording("runs/condconv", "data/new-room", out_dir="out", poses="poses.json", smooth=True)

Stages:
  1. the workdir's config, the poses file when given (deploy/poses.py), the recording (deploy/recording.py)
     and the model's restored variables (eval/runs.py), each refused with one line when wrong;
  2. one streaming pass: the reader decodes frames in a background thread; every `batch_size` frames are
     preprocessed as the training cache preprocesses them (`pipeline.preprocess_sensor`), with the poses of
     the recording's mocap at each frame or the given ones, and go through the evaluation's jitted step
     (eval/predict.py `jit_eval_step`, all modalities the recording has). With `smooth`, the online Kalman
     filter (deploy/tracking.py) follows each frame as it comes, restarting when the nodes move;
  3. outputs, each written under a temporary name and renamed into place at the end (a failed or interrupted
     run leaves none half-written): tracks.csv and tracks.json (per frame: time, mean (x, z) cm, 2x2
     covariance, the (modality, node) inputs present, ground truth and error where the recording has them),
     report.json (the errors per view, computed as bin/evaluate computes them, when there is ground truth),
     trajectory.png (eval/report.py's plot) and tracks.mp4 (deploy/video.py).

Memory does not grow with the recording's sensor data: one batch of frames is held at a time. What is kept
per frame is its track (a few dozen numbers) for the plot and the errors.

The model sees exactly what bin/evaluate gives it for the same frames (same preprocessing, same batches in
frame order, same compiled step), so on a split with its true poses the errors equal bin/evaluate's.
Differences from bin/evaluate: views are told apart as the poses change in time (the cache groups a view's
frames wherever they occur, so a placement that recurs later is one view there and two here), and the filter
skips the update of a frame without any input (bin/evaluate feeds the model's output for it).
"""
from __future__ import annotations

import csv
import json
import os
import sys
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from flexloc_jax.data import pipeline
from flexloc_jax.data.batch import host_inputs
from flexloc_jax.deploy import poses as poses_lib
from flexloc_jax.deploy.recording import Recording, open_recording
from flexloc_jax.deploy.tracking import OnlineKalman
from flexloc_jax.deploy.video import TrackVideo
from flexloc_jax.eval import kalman, metrics, report, runs
from flexloc_jax.eval.predict import jit_eval_step
from flexloc_jax.runtime.log import fmt_eta, log

OUTPUTS = ("tracks.csv", "tracks.json", "report.json", "trajectory.png", "tracks.mp4")
GDTM_FPS = 1000.0 / 66  # GDTM's frame grid; the video's rate when the recording's own cannot be told


class _Batches:
  """Host batches (the batch contract, flexloc_jax.data) of up to `size` frames, filled row by row as the
  cache is (`pipeline._preprocess`): absent (modality, node) rows zeroed and masked, a short final batch
  padded by repeating its last row with `valid` False (as BatchIterator pads)."""

  def __init__(self, rec: Recording, size: int, fixed: Optional[poses_lib.NodePoses]):
    self.pre = pipeline.preprocess_config(rec.data_config)
    self.modalities, self.size = tuple(self.pre["modalities"]), int(size)
    self.node_ids = rec.info.node_ids
    self.specs = pipeline._array_specs(self.pre, self.size)
    self.fixed_arrays = fixed.arrays() if fixed is not None else None
    self._pose_cache = {}

  def poses_of(self, frame) -> dict:
    """pose7 / node_rot / node_pos (N, ...) of a frame: the given poses, else the frame's mocap."""
    if self.fixed_arrays is not None:
      return self.fixed_arrays
    key = frame.node_rot.tobytes() + frame.node_pos_cm.tobytes()
    if key not in self._pose_cache:  # Poses are constant within a view: computed once per placement.
      self._pose_cache = {key: poses_lib.pose_arrays(frame.node_rot, frame.node_pos_cm)}
    return self._pose_cache[key]

  def build(self, frames: list) -> dict:
    batch = {name: np.zeros(shape, dt) for name, (dt, shape) in self.specs.items()}
    for i, fr in enumerate(frames):
      for j, n in enumerate(self.node_ids):
        for k, m in enumerate(self.modalities):
          x = fr.sensors.get((m, n))
          batch["modality_mask"][i, j, k] = x is not None
          if x is not None:
            batch[m][i, j] = pipeline.preprocess_sensor(m, x, self.pre)
      for name, value in self.poses_of(fr).items():
        batch[name][i] = value
      batch["target"][i] = fr.car_xz_cm
      batch["frame"][i], batch["timestamp"][i] = fr.index, fr.timestamp
    batch["valid"] = np.arange(self.size) < len(frames)
    for name in self.specs:
      batch[name][len(frames):] = batch[name][len(frames) - 1]
    return batch


class _Outputs:
  """The output files under temporary names in `out_dir`; `commit` renames them into place, `discard`
  removes them."""

  def __init__(self, out_dir: str, names: tuple):
    self.out_dir = out_dir
    os.makedirs(out_dir, exist_ok=True)
    self.tmp = {}
    for name in names:
      stem, ext = os.path.splitext(name)
      self.tmp[name] = os.path.join(out_dir, f".{stem}.tmp-{os.getpid()}{ext}")  # ext: the writers' format

  def path(self, name: str) -> str:
    return self.tmp[name]

  def commit(self) -> list:
    for name, tmp in self.tmp.items():
      os.replace(tmp, os.path.join(self.out_dir, name))
    for name in set(OUTPUTS) - set(self.tmp):  # an output of an earlier run this run did not write
      stale = os.path.join(self.out_dir, name)
      if os.path.isfile(stale):
        os.remove(stale)
    return [os.path.join(self.out_dir, n) for n in self.tmp]

  def discard(self) -> None:
    for tmp in self.tmp.values():
      if os.path.exists(tmp):
        os.remove(tmp)


def _modalities_text(mask: np.ndarray, modalities: tuple, node_ids: tuple) -> dict:
  """{modality: [nodes with it]} of a frame's mask (N, M), modalities without any node left out."""
  return {m: [int(n) for j, n in enumerate(node_ids) if mask[j, k]] for k, m in enumerate(modalities)
          if mask[:, k].any()}


class _Progress:
  """A progress line on stderr every 10 s (every second on a terminal), with the rate and the time left."""

  def __init__(self, total: int, enabled: bool):
    self.total, self.enabled = total, enabled
    self.every = 1.0 if sys.stderr.isatty() else 10.0
    self.start = self.last = time.monotonic()

  def update(self, done: int, final: bool = False) -> None:
    now = time.monotonic()
    if not self.enabled or (not final and now - self.last < self.every):
      return
    self.last = now
    rate = done / max(now - self.start, 1e-9)
    left = f"done in {fmt_eta(now - self.start)}" if final else f"ETA {fmt_eta((self.total - done) / max(rate, 1e-9))}"
    log(f"predict: {done}/{self.total} frames, {rate:.1f} frames/s, {left}")


class _Sink:
  """Consumes the pass frame by frame: streams tracks.csv, tracks.json and the video, and keeps each frame's
  track (not its sensor data) for report.json and trajectory.png."""

  def __init__(self, outputs: _Outputs, header: dict, modalities: tuple, node_ids: tuple, smooth: bool,
               video: Optional[TrackVideo]):
    self.modalities, self.node_ids, self.smooth, self.video = modalities, node_ids, smooth, video
    self.csv_fh = open(outputs.path("tracks.csv"), "w", newline="")
    self.csv = csv.writer(self.csv_fh)
    cols = ["frame", "timestamp", "view", "x_cm", "z_cm", "cov_xx", "cov_xz", "cov_zz", "has_input", "modalities"]
    if smooth:  # the track is the filter's; the model's own per-frame Gaussian beside it
      cols += ["model_x_cm", "model_z_cm", "model_cov_xx", "model_cov_xz", "model_cov_zz"]
    self.csv.writerow(cols + ["gt_x_cm", "gt_z_cm", "error_cm"])
    self.json_fh = open(outputs.path("tracks.json"), "w")
    self.json_fh.write(json.dumps(header, indent=1)[:-2] + ',\n "frames": [\n')  # streamed: one frame a line
    self.rows = 0
    self.kept = {k: [] for k in ("view", "frame", "timestamp", "target", "mean", "cov", "track_mean", "track_cov",
                                 "has_input", "modality_mask")}

  def add(self, fr, view: int, view_name: str, out: dict, i: int, track: tuple, batch: dict, images: list) -> None:
    """Frame `fr`, row `i` of the batch and of the step's outputs `out`; `track` its (mean, cov) estimate."""
    mean, cov = out["mean"][i].astype(np.float64), out["cov"][i].astype(np.float64)
    tmean, tcov = (np.asarray(a, np.float64) for a in track)
    mask = batch["modality_mask"][i]
    target = batch["target"][i].astype(np.float64)  # float32, as the cache holds it (and bin/evaluate scores)
    truth = target if np.all(np.isfinite(target)) else None
    error = float(np.linalg.norm(tmean - truth)) if truth is not None else None
    present = _modalities_text(mask, self.modalities, self.node_ids)
    has_input = bool(out["has_input"][i])
    f = lambda v: f"{v:.3f}"
    row = [fr.index, fr.timestamp, view_name, f(tmean[0]), f(tmean[1]), f(tcov[0, 0]), f(tcov[0, 1]), f(tcov[1, 1]),
           int(has_input), " ".join(f"{m}:{','.join(map(str, n))}" for m, n in present.items())]
    if self.smooth:
      row += [f(mean[0]), f(mean[1]), f(cov[0, 0]), f(cov[0, 1]), f(cov[1, 1])]
    row += [f(truth[0]), f(truth[1]), f(error)] if truth is not None else ["", "", ""]
    self.csv.writerow(row)
    doc = {"frame": fr.index, "timestamp": fr.timestamp, "view": view_name,
           "mean_cm": [round(float(v), 4) for v in tmean], "cov_cm2": np.round(tcov, 4).tolist(),
           "has_input": has_input, "modalities": present}
    if self.smooth:
      doc.update(model_mean_cm=[round(float(v), 4) for v in mean], model_cov_cm2=np.round(cov, 4).tolist())
    doc.update(ground_truth_cm=None if truth is None else [round(float(v), 4) for v in truth],
               error_cm=None if error is None else round(error, 4))
    self.json_fh.write((",\n" if self.rows else "") + "  " + json.dumps(doc))
    self.rows += 1
    for k, v in (("view", view), ("frame", fr.index), ("timestamp", fr.timestamp), ("has_input", has_input),
                 ("target", target), ("mean", mean), ("cov", cov), ("track_mean", tmean),
                 ("track_cov", tcov), ("modality_mask", mask)):
      self.kept[k].append(v)
    if self.video is not None:
      caption = (f"frame {fr.index}  " + (" ".join(f"{m}:{''.join(map(str, n))}" for m, n in present.items())
                                          or "no input") + (f"  error {error:.1f} cm" if error is not None else ""))
      self.video.add(images, tmean, tcov, truth, caption)

  def abort(self) -> None:
    """Closes the streams after a failure (their temporary files are then removed)."""
    for fh in (self.csv_fh, self.json_fh):
      fh.close()
    if self.video is not None:
      self.video.close()

  def close(self) -> dict:
    """Closes the streams; returns the kept per-frame columns as arrays."""
    self.csv_fh.close()
    self.json_fh.write("\n ]\n}\n")
    self.json_fh.close()
    if self.video is not None:
      self.video.close()
    return {k: np.asarray(v) for k, v in self.kept.items()}


def _stream(run, rec: Recording, fixed, fixed_name: str, batch_size: int, smooth: bool, std_acc: float,
            sink: "_Sink", progress: bool) -> tuple[dict, list]:
  """The pass (module docstring, stage 2) -> (the kept columns, the views [(name, rot, pos_cm)], the sink)."""
  batches = _Batches(rec, batch_size, fixed)
  eval_step = jit_eval_step(run.model, calibration=run.calibration)
  keep = jnp.ones(len(batches.modalities), bool)
  known = pipeline._known_views(rec.path, len(rec.info.node_ids)) if fixed is None else []
  grouper, views, names = pipeline._ViewGrouper(), [], []
  kf, last_view = OnlineKalman(std_acc), None
  bar = _Progress(rec.num_frames, progress)
  done = 0

  def flush(chunk):
    nonlocal last_view, done
    batch = batches.build(chunk)
    out = jax.device_get(eval_step(run.variables, {k: jnp.asarray(v) for k, v in host_inputs(batch).items()}, keep))
    for i, fr in enumerate(chunk):
      rot = fixed.rotation if fixed is not None else fr.node_rot
      pos = fixed.position_m * 100.0 if fixed is not None else fr.node_pos_cm
      view = grouper(rot, pos)
      if view == len(views):  # a new placement: named as the cache names it (views.json, else view<k>)
        names.append(fixed_name if fixed is not None else
                     pipeline._name_views(grouper.poses, known, os.path.basename(rec.path))[view])
        views.append((names[view], np.asarray(rot, np.float64), np.asarray(pos, np.float64)))
      if view != last_view:
        kf.reset()
        if sink.video is not None:
          sink.video.set_view(rot, pos, names[view])
      last_view = view
      if smooth:
        obs_mask = out["obs_mask"][i] & out["has_input"][i]
        track = kf.update(out["obs_mean"][i], out["obs_cov"][i], obs_mask, fr.timestamp)
      else:
        track = (out["mean"][i], out["cov"][i])
      images = [fr.sensors.get(("camera", n)) for n in rec.info.node_ids] if sink.video is not None else None
      sink.add(fr, view, names[view], out, i, track, batch, images)
    done += len(chunk)
    bar.update(done)

  chunk = []
  frames = rec.frames()
  try:
    for fr in frames:
      chunk.append(fr)
      if len(chunk) == batches.size:
        flush(chunk)
        chunk = []
    if chunk:
      flush(chunk)
  finally:
    frames.close()
  bar.update(done, final=True)
  return sink.close(), views


def _errors(kept: dict, view_names: list, smooth: bool) -> Optional[dict]:
  """report.json's errors: metrics.per_view_stats (bin/evaluate's) of the model's per-frame Gaussian and,
  with `smooth`, of the filter, over the frames with ground truth; None without any."""
  rows = np.all(np.isfinite(kept["target"]), axis=1)
  if not rows.any():
    return None
  est = {"frame": (kept["mean"], kept["cov"])}
  if smooth:
    est["kalman"] = (kept["track_mean"], kept["track_cov"])
  return {e: metrics.per_view_stats(metrics.frame_metrics(m[rows], c[rows], kept["target"][rows]),
                                    kept["view"][rows], view_names) for e, (m, c) in est.items()}


def _trajectories(outputs: _Outputs, kept: dict, views: list, title: str, smooth: bool) -> None:
  """trajectory.png of the first view (eval/report.py's plot; every view's when there are several, as
  trajectory_<view>.png beside it)."""
  frames = {"view": kept["view"], "frame": kept["frame"], "target": kept["target"],
            "node_rot": np.stack([views[v][1] for v in kept["view"]]),
            "node_pos": np.stack([views[v][2] for v in kept["view"]])}
  est = {"frame": (kept["mean"], kept["cov"])}
  if smooth:
    est["kalman"] = (kept["track_mean"], kept["track_cov"])
  names = [name for name, _, _ in views]
  report.write_trajectory(outputs.path("trajectory.png"), frames, est, 0, names[0], title)
  for v in range(1, len(views)):
    name = f"trajectory_{names[v]}.png"
    outputs.tmp[name] = os.path.join(outputs.out_dir, f".trajectory_{names[v]}.tmp-{os.getpid()}.png")
    report.write_trajectory(outputs.tmp[name], frames, est, v, names[v], title)


def _fps(rec: Recording) -> float:
  """The recording's frame rate from its median frame interval (GDTM's 15.15 Hz when it cannot tell)."""
  dt = np.diff(rec.info.timestamps)
  dt = dt[dt > 0]
  return 1000.0 / float(np.median(dt)) if len(dt) else GDTM_FPS


def predict_recording(workdir: str, data: str, out_dir: Optional[str] = None, poses: Optional[str] = None,
                      smooth: bool = False, batch_size: Optional[int] = None, video: bool = True,
                      std_acc: float = kalman.DEFAULT_STD_ACC_CM_S2, progress: bool = True) -> dict:
  """Runs the workdir's model over the recording `data` (module docstring); returns report.json's dict.
  `poses`: a poses file (deploy/poses.py) for every frame, else each frame's mocap poses. `out_dir` defaults
  to `<workdir>/predict/<recording name>`."""
  config = runs.load_config(workdir)                                  # cheap checks first
  num_nodes = int(config.data.num_nodes)
  fixed = poses_lib.load_poses(poses, num_nodes) if poses else None
  rec = open_recording(data, config, have_poses=fixed is not None, video=video)
  run = runs.load_run(workdir)
  bs = int(batch_size or config.train.eval_batch_size)
  if bs < 1:
    raise ValueError(f"--batch_size={bs}: expected at least 1")
  out_dir = os.path.abspath(out_dir or os.path.join(run.workdir, "predict", os.path.basename(rec.path)))
  fixed_name = os.path.splitext(os.path.basename(poses))[0] if poses else ""
  log(f"predict: {run.workdir} (step {run.step}) on {rec.path}: {rec.num_frames} frames, modalities "
      f"{', '.join(rec.modalities)}" + (f" (absent, masked: {', '.join(rec.missing)})" if rec.missing else "") +
      f"; poses from {poses or 'the recording mocap'}" + ("; online Kalman filter" if smooth else ""))
  names = OUTPUTS if video else tuple(n for n in OUTPUTS if n != "tracks.mp4")
  outputs = _Outputs(out_dir, names)
  header = {"workdir": run.workdir, "step": run.step, "recording": rec.path,
            "poses": os.path.abspath(poses) if poses else "recording mocap",
            "track": "online Kalman filter" if smooth else "model per-frame Gaussian", "units": "cm, cm^2"}
  sink = None
  try:
    vid = TrackVideo(outputs.path("tracks.mp4"), num_nodes, _fps(rec)) if video else None
    sink = _Sink(outputs, header, tuple(config.data.modalities), rec.info.node_ids, smooth, vid)
    t0 = time.monotonic()
    kept, views = _stream(run, rec, fixed, fixed_name, bs, smooth, std_acc, sink, progress)
    seconds = time.monotonic() - t0
    view_names = [name for name, _, _ in views]
    doc = {**header, "frames": int(len(kept["frame"])), "frames_without_input": int((~kept["has_input"]).sum()),
           "frames_with_ground_truth": int(np.all(np.isfinite(kept["target"]), axis=1).sum()),
           "modalities": {"used": list(rec.modalities), "absent": list(rec.missing)},
           "availability": metrics.availability(kept, tuple(config.data.modalities), view_names),
           "views": [{"name": n, "nodes": poses_lib.describe(poses_lib.NodePoses(r, p / 100.0))} for n, r, p in views],
           "errors": _errors(kept, view_names, smooth), "seconds": seconds,
           "frames_per_s": len(kept["frame"]) / max(seconds, 1e-9)}
    _trajectories(outputs, kept, views, f"{report.variant_label(config)} ({config.size}), {os.path.basename(rec.path)}",
                  smooth)
    with open(outputs.path("report.json"), "w") as fh:
      json.dump(doc, fh, indent=1)
  except BaseException:
    if sink is not None and not sink.json_fh.closed:
      sink.abort()
    outputs.discard()
    raise
  doc["outputs"] = outputs.commit()
  errors = doc["errors"]
  log(f"predict: {doc['frames']} frames at {doc['frames_per_s']:.1f} frames/s" +
      ("".join(f"; {e} view average {s['view_average_cm']:.2f} cm" for e, s in errors.items()) if errors else
       "; no ground truth") + f"; outputs in {out_dir}")
  return doc
