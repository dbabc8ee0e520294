"""Putting a trained model to work on new node placements, without labels (docs/DEPLOY.md).

  predict.py     bin/predict: a model over a GDTM-layout recording -> tracks.csv/json, report.json,
                 trajectory.png, tracks.mp4; streaming, with the online Kalman filter on request
  export.py      bin/export: the eval forward as a serialized jax.export artifact + a JSON sidecar
  localizer.py   `Localizer`: frame-at-a-time localization from a workdir or an export
  poses.py       the --poses file format, its validation, and the pose arrays the model takes
  recording.py   opening a recording: which modalities it holds, mocap optional, streamed frames
  tracking.py    the online (causal) Kalman filter, eval/kalman.py's step one frame at a time
  video.py       tracks.mp4: the nodes' camera frames beside the top-down track

Everything here reuses the evaluation's step (eval/predict.py), the cache's preprocessing (data/pipeline.py)
and the Kalman filter (eval/kalman.py), so a deployed model computes what bin/evaluate scored.
"""
from flexloc_jax.deploy.localizer import Localizer

__all__ = ["Localizer"]
