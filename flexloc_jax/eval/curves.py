"""The training curve of a workdir: train loss and validation error against step, from its metrics.jsonl
(runtime/log.py MetricWriter), drawn as training_curve.png beside it at the end of bin/train."""
from __future__ import annotations

import json
import os
from typing import Optional

from flexloc_jax.runtime.figures import save_figure


def read_metrics(path: str) -> dict:
  """{kind: {step: row}} of a metrics.jsonl. A resumed run appends the steps it redoes after its last
  checkpoint again; the last row of a (kind, step) is the one of the run that went on, so it is kept. A
  malformed line (a write cut short by a kill) is skipped."""
  rows: dict = {}
  with open(path) as fh:
    for line in fh:
      try:
        row = json.loads(line)
      except json.JSONDecodeError:
        continue
      if isinstance(row, dict) and "kind" in row and "step" in row:
        rows.setdefault(row["kind"], {})[int(row["step"])] = row
  return rows


def write_training_curve(workdir: str, out: Optional[str] = None) -> Optional[str]:
  """Draws `<workdir>/training_curve.png` (or `out`): the train loss above (on a symlog scale when it spans
  more than a decade or goes below zero, as the Gaussian NLL does from its start in the thousands), the train
  batch's and the validation's mean error (cm) below, against step. Returns the path, or None when the
  workdir has no metrics yet."""
  path = os.path.join(workdir, "metrics.jsonl")
  rows = read_metrics(path) if os.path.exists(path) else {}
  train, val = rows.get("train", {}), rows.get("val", {})
  if not train and not val:
    return None
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  out = out or os.path.join(workdir, "training_curve.png")
  fig, (ax_loss, ax_err) = plt.subplots(2, 1, figsize=(7.0, 6.4), sharex=True)
  steps = sorted(s for s in train if "loss" in train[s])
  loss = [train[s]["loss"] for s in steps]
  ax_loss.plot(steps, loss, "-", color="C0", lw=1, label="train loss (batch)")
  if loss and (min(loss) <= 0 or max(loss) > 10 * min(loss)):  # over a decade, or below zero: symlog
    ax_loss.set_yscale("symlog", linthresh=1.0)
  ax_loss.set_ylabel("loss (NLL + weighted MSE)")
  ax_loss.legend(loc="best")
  steps = sorted(s for s in train if "dist_cm" in train[s])
  ax_err.plot(steps, [train[s]["dist_cm"] for s in steps], "-", color="C0", lw=1, alpha=0.6,
              label="train batch mean error")
  steps = sorted(s for s in val if "mean_dist_cm" in val[s])
  ax_err.plot(steps, [val[s]["mean_dist_cm"] for s in steps], "o-", color="C3", ms=4, label="validation mean error")
  if steps:
    best = min(steps, key=lambda s: val[s]["mean_dist_cm"])
    ax_err.plot([best], [val[best]["mean_dist_cm"]], "*", color="C3", ms=12,
                label=f"best validation (step {best}: {val[best]['mean_dist_cm']:.1f} cm)")
  ax_err.set_xlabel("step")
  ax_err.set_ylabel("mean error (cm)")
  ax_err.legend(loc="best")
  fig.suptitle(f"Training curve: {os.path.basename(os.path.abspath(workdir))}")
  return save_figure(fig, out)
