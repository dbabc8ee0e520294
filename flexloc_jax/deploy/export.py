"""bin/export: a trained model's evaluation forward as a serialized `jax.export` artifact (StableHLO), which
runs wherever jax and numpy are installed, without this package.

  doc = export_workdir("runs/condconv", "model.jaxexport")      # writes model.jaxexport and model.jaxexport.json
  exported, sidecar = load_export("model.jaxexport")

The artifact is eval/predict.py's eval step (`make_eval_step`, the function bin/evaluate and bin/predict run)
with the workdir's restored variables folded in as constants, and:
  - a symbolic batch dimension `b`: one artifact serves any batch size;
  - the modality mask as an input (`modality_mask` (b, N, M)): one artifact serves any subset of sensors,
    absent ones given as zeros with their mask False;
  - its inputs positional, in the sidecar's `inputs` order, and its outputs a dict (`outputs`).
The JSON sidecar (`<FILE>.json`) holds what a caller needs beside the artifact: input and output names,
shapes and dtypes, the preprocessing constants (`pipeline.preprocess_config`) and what each input holds, the
pose convention, the Kalman filter's constants, and the artifact's sha256 (so that a sidecar is never paired
with another artifact). Both files are written under temporary names and renamed into place.

Shape letters: b batch (symbolic), N nodes, M modalities, K observations per frame.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Optional, Sequence

import jax
import numpy as np

from flexloc_jax import config as config_lib
from flexloc_jax.data import pipeline
from flexloc_jax.eval import kalman, runs
from flexloc_jax.eval.predict import make_eval_step
from flexloc_jax.models.spec import resolve_convs

FORMAT = "flexloc-jax export 1"
POSE_KEYS = ("pose7", "node_rot", "node_pos", "modality_mask")  # after the modalities, in this order
INPUT_CONTENT = {
    "camera": "RGB uint8: the decoded image resized to camera_hw (cv2.INTER_AREA, in float32), then one min-max "
              "stretch over all channels to 0..255 (rint); zeros where absent",
    "depth": "uint8: the grey (luma) of the colour-mapped depth JPEG, resized to depth_hw and stretched as the camera",
    "audio": "float32: the four raw microphones (ReSpeaker columns 1..4) of one 66 ms chunk, right-padded with zeros",
    "radar": "float32: the range-Doppler map (range bins x Doppler bins), (x - radar_mean) / radar_std",
    "pose7": "float32 [qx, qy, qz, qw, px, py, pz]: see pose_convention",
    "node_rot": "float32: the global->local rotation R of each node",
    "node_pos": "float32: each node's position T in centimetres",
    "modality_mask": "bool: True where that (node, modality) input is present; M in preprocessing.modalities order",
}
OUTPUT_CONTENT = {
    "mean": "float32 (b, 2): the car's ground-plane (x, z), cm, the model's per-frame Gaussian",
    "cov": "float32 (b, 2, 2): its covariance, cm^2",
    "has_input": "bool (b,): whether the row had any input (the output of a row without is uninformative)",
    "obs_mean": "float32 (b, K, 2): the Gaussians a Kalman filter over time takes (one per frame for early fusion)",
    "obs_cov": "float32 (b, K, 2, 2)",
    "obs_mask": "bool (b, K): which observations are available",
}
POSE_CONVENTION = {
    "frame": "the motion-capture frame, metres, y vertical; the ground plane is x-z",
    "rotation": "R is global->local: a global point p is seen by the node at R (p - T)",
    "pose7": "[qx, qy, qz, qw, px, py, pz]: the scalar-last unit quaternion of R itself, with the sign scipy's "
             "Rotation.from_matrix(R).as_quat() gives (Markley's branch on the largest of R00, R11, R22, trace; "
             "computed in float64), then T in metres",
    "node_pos": "T in centimetres (the same position as pose7's, x100)",
}


def input_names(modalities: Sequence[str]) -> tuple:
  """The artifact's positional inputs: the model's modalities, then POSE_KEYS."""
  return tuple(modalities) + POSE_KEYS


def input_specs(data_config, batch) -> list:
  """[(name, shape, dtype)] of the inputs with leading dimension `batch` (an int or a symbolic dimension),
  the shapes of the batch contract (pipeline._array_specs)."""
  pre = pipeline.preprocess_config(data_config)
  specs = pipeline._array_specs(pre, 1)
  return [(name, (batch,) + tuple(specs[name][1][1:]), np.dtype(specs[name][0]))
          for name in input_names(pre["modalities"])]


def model_for_platforms(model, model_config, platforms: Optional[Sequence[str]] = None):
  """`model` with the convolutions `auto` resolves to on `platforms` (models.spec.resolve_convs: the matmul
  forms when every platform is a CPU, XLA's own convolution when the artifact may run on an accelerator),
  the same weights; an explicit `model.cnn_conv` / `model.resnet_conv` is kept."""
  backend = "cpu" if all(p == "cpu" for p in (platforms or (jax.default_backend(),))) else "accelerator"
  cnn_conv, resnet_conv = resolve_convs(model_config.cnn_conv, model_config.resnet_conv, backend)
  if (cnn_conv, resnet_conv) == (model.spec.cnn_conv, model.spec.resnet_conv):
    return model
  return type(model)(dataclasses.replace(model.spec, cnn_conv=cnn_conv, resnet_conv=resnet_conv))


def export_forward(model, variables, data_config, platforms: Optional[Sequence[str]] = None,
                   calibration: Optional[dict] = None) -> jax.export.Exported:
  """The eval step of `model` with `variables` (and a late-fusion run's observer weights, `calibration`) as
  constants, exported with a symbolic batch dimension; for `platforms` (default: jax's default backend). Pass
  `model_for_platforms(model, ...)` when the platforms are not the ones the model was built for."""
  step = make_eval_step(model, calibration)
  names = input_names(model.spec.modalities)
  keep = np.ones(len(model.spec.modalities), bool)  # the subset is the caller's modality_mask

  def forward(*arrays):
    return step(variables, dict(zip(names, arrays)), keep)

  (b,) = jax.export.symbolic_shape("b")
  args = [jax.ShapeDtypeStruct(shape, dtype) for _, shape, dtype in input_specs(data_config, b)]
  return jax.export.export(jax.jit(forward), platforms=tuple(platforms) if platforms else None)(*args)


def _shape(shape) -> list:
  return [d if isinstance(d, int) else str(d) for d in shape]


def sidecar(exported: jax.export.Exported, model, config, artifact: bytes, artifact_name: str,
            workdir: str = "", step: Optional[int] = None, calibration: Optional[dict] = None) -> dict:
  """The JSON sidecar's document (module docstring) of `model` built from `config`."""
  names = input_names(model.spec.modalities)
  leaf = jax.tree_util.tree_unflatten(exported.out_tree, range(len(exported.out_avals)))  # {name: leaf index}
  out_avals = {name: exported.out_avals[i] for name, i in leaf.items()}
  return {
      "format": FORMAT,
      "artifact": artifact_name, "sha256": hashlib.sha256(artifact).hexdigest(), "bytes": len(artifact),
      "jax_version": jax.__version__, "platforms": list(exported.platforms),
      "calling_convention_version": exported.calling_convention_version,
      "model": {"variant": config_lib.variant_name(config), "size": config.size, "workdir": workdir,
                "step": step, "compute_dtype": str(config.train.compute_dtype)},
      "call": "jax.export.deserialize(artifact bytes).call(*arrays in the order of 'inputs') -> dict of 'outputs'",
      "inputs": [{"name": n, "shape": _shape(a.shape), "dtype": str(a.dtype), "content": INPUT_CONTENT[n]}
                 for n, a in zip(names, exported.in_avals)],
      "outputs": [{"name": n, "shape": _shape(out_avals[n].shape), "dtype": str(out_avals[n].dtype),
                   "content": OUTPUT_CONTENT.get(n, "")} for n in OUTPUT_CONTENT if n in out_avals],
      "preprocessing": pipeline.preprocess_config(config.data),
      "pose_convention": POSE_CONVENTION,
      "kalman": {"std_acc_cm_s2": kalman.DEFAULT_STD_ACC_CM_S2, "init_pos_var_cm2": kalman.INIT_POS_VAR_CM2,
                 "init_vel_var_cm2_s2": kalman.INIT_VEL_VAR_CM2_S2,
                 "model": "constant velocity, state [x, z, vx, vz]; see flexloc_jax/eval/kalman.py"},
      "headline": model.HEADLINE,
      # Late fusion's observer weights, fitted on val (eval/calibration.py), already applied to the outputs.
      "calibration": calibration,
  }


def _write_atomically(path: str, data: bytes) -> str:
  """Writes `data` under a temporary name beside `path`; returns that name (renamed by the caller)."""
  tmp = os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.tmp-{os.getpid()}")
  with open(tmp, "wb") as fh:
    fh.write(data)
    fh.flush()
    os.fsync(fh.fileno())
  return tmp


def _check_out(out: str) -> str:
  out = os.path.abspath(out)
  if os.path.isdir(out):
    raise IsADirectoryError(f"--out={out}: is a directory; expected the artifact's file name")
  parent = os.path.dirname(out)
  if not os.path.isdir(parent):
    raise FileNotFoundError(f"--out={out}: directory {parent} does not exist")
  return out


def export_model(model, variables, config, out: str, platforms: Optional[Sequence[str]] = None,
                 workdir: str = "", step: Optional[int] = None, calibration: Optional[dict] = None) -> dict:
  """Exports `model` with `variables` to `out` and `out`.json (both renamed into place); returns the sidecar."""
  out = _check_out(out)
  exported = export_forward(model_for_platforms(model, config.model, platforms), variables, config.data, platforms,
                            calibration)
  artifact = bytes(exported.serialize())
  doc = sidecar(exported, model, config, artifact, os.path.basename(out), workdir, step, calibration)
  tmps = []
  try:
    tmps.append((_write_atomically(out, artifact), out))
    tmps.append((_write_atomically(out + ".json", (json.dumps(doc, indent=1) + "\n").encode()), out + ".json"))
    for tmp, final in tmps:
      os.replace(tmp, final)
  except BaseException:
    for tmp, _ in tmps:
      if os.path.exists(tmp):
        os.remove(tmp)
    raise
  return doc


def export_workdir(workdir: str, out: str, platforms: Optional[Sequence[str]] = None) -> dict:
  """Exports the workdir's best (else latest) checkpoint to `out` and `out`.json; returns the sidecar."""
  _check_out(out)  # before the restore: a wrong --out is said at once
  run = runs.load_run(workdir)
  return export_model(run.model, run.variables, run.config, out, platforms, run.workdir, run.step, run.calibration)


def load_export(path: str) -> tuple[jax.export.Exported, dict]:
  """The artifact at `path` and its sidecar `path`.json, checked to belong together."""
  side_path = path + ".json"
  for p, what in ((path, "artifact"), (side_path, "sidecar")):
    if not os.path.isfile(p):
      raise FileNotFoundError(f"{p}: no such file (the export's {what}; bin/export writes both)")
  with open(path, "rb") as fh:
    artifact = fh.read()
  try:
    with open(side_path) as fh:
      doc = json.load(fh)
    if doc.get("format") != FORMAT:
      raise ValueError(f"format {doc.get('format')!r}, expected {FORMAT!r}")
  except (ValueError, AttributeError) as e:
    raise ValueError(f"{side_path}: not a sidecar written by bin/export ({e})") from None
  if hashlib.sha256(artifact).hexdigest() != doc.get("sha256"):
    raise ValueError(f"{side_path}: its sha256 does not match {path}; the two files are from different exports")
  try:
    exported = jax.export.deserialize(bytearray(artifact))
  except Exception as e:  # jax raises several kinds on a foreign or damaged artifact
    raise ValueError(f"{path}: cannot deserialize the jax.export artifact ({type(e).__name__}: {e})") from None
  return exported, doc
