"""One figure of one frame of a (synthetic or real) GDTM dataset: every modality of every node, plus a map.

  from flexloc_jax.sim import show as sim_show
  sim_show.show_frames("data/synthetic-cpu", view="test00", frame=0, out_png="frame.png")

or `bin/show_frames --data=DIR [--view=NAME] [--frame=K] --out=FILE.png`. Rows are nodes 1..3; columns are
camera (RGB), depth (the grey level the networks see: luma of the colour-mapped JPEG), radar range-Doppler
(raw units) and the four raw microphone waveforms; a last column shows the top-down map (track, walls, the
car at this frame and each node's position and camera field of view).

Everything is read through the GDTM reader (`flexloc_jax.data.gdtm`), so the figure shows what a model
gets. `data` is a dataset root with `views.json` (as `bin/simulate` writes; `view` names a view, default
the first test view, and `frame` counts from that view's first frame), or a single split directory (then
`frame` counts from the split's first frame and `view` must be unset).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from flexloc_jax.runtime.figures import save_figure
from flexloc_jax.sim import scene as sim_scene
from flexloc_jax.sim import sensors as sim_sensors

FRAME_MS = 66


def _locate(data_dir: str, view: str | None, frame: int):
  """(split_dir, timestamp or None (= the split's frame `frame`), title) of the requested frame."""
  views_path = os.path.join(data_dir, "views.json")
  if not os.path.isfile(views_path):
    if not os.path.isfile(os.path.join(data_dir, "mocap.hdf5")):
      raise FileNotFoundError(f"{data_dir}: neither a dataset root (views.json) nor a split (mocap.hdf5)")
    if view is not None:
      raise ValueError(f"--view={view}: {data_dir} is a split directory without views.json; omit --view")
    return data_dir, None, f"{os.path.basename(os.path.normpath(data_dir))} frame {frame}"
  with open(views_path) as f:
    doc = json.load(f)
  views = doc["views"]
  if view is None:
    view = next((v["name"] for v in views if v.get("split") == "test"), views[0]["name"])
  match = [v for v in views if v["name"] == view]
  if not match:
    raise ValueError(f"--view={view}: not in {views_path} (views: {', '.join(v['name'] for v in views)})")
  v = match[0]
  n = int(v.get("num_frames", 0))
  if not 0 <= frame < n:
    raise ValueError(f"--frame={frame}: view {view} has frames 0..{n - 1}")
  ts = int(v["first_timestamp_ms"]) + FRAME_MS * frame
  title = f"{view} ({v['split']}, {v.get('lighting', '?')} light, {v.get('motion', '?')} motion) frame {frame}"
  return os.path.join(data_dir, v["split"]), ts, title


def read_frame(split_dir: str, timestamp: int | None, frame: int = 0):
  """The reader's `Frame` at `timestamp` (or the split's frame index `frame` when timestamp is None)."""
  from flexloc_jax.data import gdtm

  info = gdtm.scan_split(split_dir)
  if timestamp is None:
    if not 0 <= frame < info.num_frames:
      raise ValueError(f"--frame={frame}: {split_dir} has frames 0..{info.num_frames - 1}")
    timestamp = int(info.timestamps[frame])
  if timestamp not in set(info.timestamps.tolist()):
    raise ValueError(f"{split_dir}: no mocap frame at timestamp {timestamp}")
  # Read only the wanted tick: GDTM writes every stream (radar held) at every tick, so nothing earlier is
  # needed for the forward fill; if a stream lacks that tick it simply shows as unavailable.
  near = {k: ts[ts == timestamp] for k, ts in info.stream_timestamps.items()}
  one = dataclasses.replace(info, timestamps=np.array([timestamp], np.int64), stream_timestamps=near)
  return next(iter(gdtm.iter_frames(one)))


def _draw_map(ax, fr, car_colour: str = "red"):
  from matplotlib import patches

  hx, hz = sim_scene.ROOM_HALF_X, sim_scene.ROOM_HALF_Z
  ax.add_patch(patches.Rectangle((-hx, -hz), 2 * hx, 2 * hz, fill=False, lw=2, ec="0.3"))
  tx, tz = sim_scene.TRACK_HALF
  ax.add_patch(patches.Rectangle((-tx, -tz), 2 * tx, 2 * tz, fc="0.25", ec="none"))
  lx, lz, r = sim_scene.LANE_CENTRE
  for off in (-sim_scene.LANE_HALF_WIDTH, sim_scene.LANE_HALF_WIDTH):
    ax.add_patch(patches.FancyBboxPatch((-(lx - r), -(lz - r)), 2 * (lx - r), 2 * (lz - r),
                                        boxstyle=f"round,pad={r + off}", fill=False, ec="white", lw=1.5))
  car = fr.car_cm / 100.0
  if np.all(np.isfinite(car)):
    ax.plot(car[0], car[2], "s", color=car_colour, ms=8, mec="k", label="car")
  half_fov = math.radians(sim_scene.CAMERA_HFOV_DEG) / 2
  for k in range(fr.node_rot.shape[0]):
    rot = fr.node_rot[k]
    pos = fr.node_pos_cm[k] / 100.0
    fwd = rot.T @ np.array([0.0, 0.0, 1.0])
    yaw = math.atan2(fwd[0], fwd[2])
    for a in (yaw - half_fov, yaw + half_fov):
      ax.plot([pos[0], pos[0] + 2.5 * math.sin(a)], [pos[2], pos[2] + 2.5 * math.cos(a)], "-", c=f"C{k}", lw=0.8)
    ax.arrow(pos[0], pos[2], 0.6 * fwd[0], 0.6 * fwd[2], width=0.04, color=f"C{k}")
    ax.text(pos[0] - 0.45 * fwd[0], pos[2] - 0.45 * fwd[2], f"node {k + 1}\n{pos[1]:.2f} m high", ha="center",
            va="center", fontsize=7, color=f"C{k}")
  ax.set_xlim(-hx - 0.2, hx + 0.2)
  # World is right-handed with y up: seen from above, +z points down the page when +x points right.
  ax.set_ylim(hz + 0.2, -hz - 0.2)
  ax.set_aspect("equal")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("z (m)")
  ax.set_title("map, seen from above")


def show_frames(data_dir, view: str | None = None, frame: int = 0, out_png="frame.png", top_down: bool = True) -> str:
  """Writes one PNG with every modality of every node at one frame (and the map); returns its path."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt

  data_dir = os.fspath(data_dir)
  split_dir, ts, title = _locate(data_dir, view, int(frame))
  fr = read_frame(split_dir, ts, int(frame))
  nodes = sorted({k[1] for k in fr.sensors})
  cols = 5 if top_down else 4
  fig = plt.figure(figsize=(4.0 * cols, 2.9 * 3))
  grid = fig.add_gridspec(3, cols, width_ratios=[1.5, 1.1, 0.8, 1.2] + ([2.0] if top_down else []))
  car = fr.car_cm
  fig.suptitle(f"{title} | ts {fr.timestamp} | car (x, z) = ({car[0]:.0f}, {car[2]:.0f}) cm")
  r_max = sim_sensors.RADAR_RANGE_BINS * sim_sensors.RADAR_RANGE_RES_M
  v_max = sim_sensors.RADAR_DOPPLER_BINS / 2 * sim_sensors.RADAR_DOPPLER_RES_MPS
  for row, node in enumerate(nodes[:3]):
    panels = [grid[row, c] for c in range(4)]
    ax = fig.add_subplot(panels[0])
    if fr.available("camera", node):
      ax.imshow(fr.sensors[("camera", node)])
    ax.set_title(f"node {node} camera", fontsize=9)
    ax.axis("off")
    ax = fig.add_subplot(panels[1])
    if fr.available("depth", node):
      ax.imshow(fr.sensors[("depth", node)], cmap="gray", vmin=0, vmax=255)
    ax.set_title(f"node {node} depth: luma of its colour map (the model input)", fontsize=9)
    ax.axis("off")
    ax = fig.add_subplot(panels[2])
    if fr.available("radar", node):
      im = ax.imshow(fr.sensors[("radar", node)], aspect="auto", origin="lower", cmap="viridis",
                     extent=(-v_max, v_max, 0, r_max))
      fig.colorbar(im, ax=ax, fraction=0.08)
    ax.set_title("range-Doppler (raw)", fontsize=9)
    ax.set_xlabel("m/s", fontsize=8)
    ax.set_ylabel("range (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax = fig.add_subplot(panels[3])
    if fr.available("audio", node):
      wave = fr.sensors[("audio", node)]
      t_ms = np.arange(wave.shape[1]) / 16.0
      scale = max(float(np.abs(wave).max()), 1e-6)
      for m in range(wave.shape[0]):
        ax.plot(t_ms, wave[m] / scale * 0.45 + m, lw=0.5)
      ax.set_yticks(range(wave.shape[0]), [f"mic {m + 1}" for m in range(wave.shape[0])], fontsize=7)
      ax.set_title(f"audio (peak {scale:.3f})", fontsize=9)
    ax.set_xlabel("ms", fontsize=8)
    ax.tick_params(labelsize=7)
  if top_down:
    _draw_map(fig.add_subplot(grid[:, 4]), fr)
  return save_figure(fig, out_png)
