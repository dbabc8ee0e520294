"""tracks.mp4: every frame's camera images of the nodes beside a top-down map of the track, with the
estimate's 1-sigma ellipse (the reference's video_generator, drawn with OpenCV so that a frame costs
milliseconds and nothing but the current frame is held).

  video = TrackVideo(path, num_nodes=3, fps=15.15)
  video.set_view(node_rot, node_pos_cm, "test00")          # map extent, node markers and facing arrows
  video.add(images, mean_cm, cov_cm2, truth_cm, caption)   # one frame; images: RGB arrays or None per node
  video.close()

The map is seen from above as trajectory.png draws it: x to the right, z down the page, 1 m grid lines.
"""
from __future__ import annotations

import collections
import math
from typing import Optional, Sequence

import cv2
import numpy as np

from flexloc_jax.eval.metrics import COVERAGE_CHI2

HEIGHT = 480          # Pixels of the map (square) and of the column of camera tiles.
TILE_W = 284          # A 16:9 tile at HEIGHT / 3 (GDTM's camera is 480 x 270); even, as codecs want.
TRAIL = 90            # Frames of track drawn behind the current one (about 6 s at GDTM's 15 Hz).
MARGIN_M = 0.75       # Map margin around the nodes.
NODE_COLOURS = ((40, 160, 255), (255, 120, 40), (80, 200, 80), (200, 80, 200))  # BGR, per node (cycled)


class TrackVideo:
  """An mp4 (OpenCV's mp4v encoder) written one frame at a time; see the module docstring."""

  def __init__(self, path: str, num_nodes: int, fps: float):
    self.path, self.num_nodes = path, int(num_nodes)
    self.tile_h = HEIGHT // self.num_nodes
    self.size = (TILE_W + HEIGHT, self.tile_h * self.num_nodes)  # (width, height)
    self.writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), self.size)
    if not self.writer.isOpened():
      raise OSError(f"{path}: OpenCV cannot write an mp4 video here (no mp4v encoder in this cv2 build?)")
    self.frames = 0
    self.set_view(None, None, "")

  def set_view(self, rotation: Optional[np.ndarray], position_cm: Optional[np.ndarray], name: str) -> None:
    """A new placement: the map is re-centred on the nodes and the trails start again."""
    self.view_name = name
    self.trail = collections.deque(maxlen=TRAIL)
    self.truth = collections.deque(maxlen=TRAIL)
    self.nodes = []
    if rotation is None:
      self.center, self.half = np.zeros(2), 2.5
      return
    pos = np.asarray(position_cm, np.float64)[:, [0, 2]] / 100.0
    lo, hi = pos.min(0) - MARGIN_M, pos.max(0) + MARGIN_M
    self.center, self.half = (lo + hi) / 2, float(max(hi - lo)) / 2
    for k in range(len(pos)):
      fwd = np.asarray(rotation[k], np.float64).T @ np.array([0.0, 0.0, 1.0])  # optical axis in the world
      self.nodes.append((pos[k], fwd[[0, 2]] / max(np.linalg.norm(fwd[[0, 2]]), 1e-9)))

  def _px(self, xz_m) -> tuple:
    """Map pixel of a ground-plane point in metres."""
    p = (np.asarray(xz_m, np.float64) - self.center) / self.half * (HEIGHT / 2) + HEIGHT / 2
    return int(round(p[0])), int(round(p[1]))

  def _map(self, mean_cm, cov_cm2, truth_cm, caption: str) -> np.ndarray:
    img = np.full((HEIGHT, HEIGHT, 3), 245, np.uint8)
    metre = HEIGHT / 2 / self.half
    for axis in range(2):  # 1 m grid lines through whole metres
      first = math.ceil(self.center[axis] - self.half)
      for v in range(first, math.floor(self.center[axis] + self.half) + 1):
        c = int(round((v - self.center[axis]) * metre + HEIGHT / 2))
        p0, p1 = ((c, 0), (c, HEIGHT)) if axis == 0 else ((0, c), (HEIGHT, c))
        cv2.line(img, p0, p1, (210, 210, 210) if v else (150, 150, 150), 1)
    for k, (pos, fwd) in enumerate(self.nodes):
      colour = NODE_COLOURS[k % len(NODE_COLOURS)]
      c = self._px(pos)
      cv2.arrowedLine(img, c, self._px(pos + 0.5 * fwd), colour, 2, tipLength=0.25)
      cv2.circle(img, c, 7, colour, -1)
      cv2.putText(img, f"{k + 1}", (c[0] - 4, c[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    if truth_cm is not None:
      self.truth.append(self._px(np.asarray(truth_cm) / 100.0))
    if len(self.truth) > 1:
      cv2.polylines(img, [np.array(self.truth, np.int32)], False, (0, 0, 0), 2)
    self.trail.append(self._px(np.asarray(mean_cm) / 100.0))
    if len(self.trail) > 1:
      cv2.polylines(img, [np.array(self.trail, np.int32)], False, (40, 40, 220), 1)
    w, vec = np.linalg.eigh(np.asarray(cov_cm2, np.float64))
    # The 1-sigma ellipse: the 68.27% probability contour (metrics.COVERAGE_CHI2[0]).
    axes = np.sqrt(np.maximum(w, 0.0) * COVERAGE_CHI2[0]) / 100.0 * metre
    angle = math.degrees(math.atan2(vec[1, 0], vec[0, 0]))
    centre = self.trail[-1]
    cv2.ellipse(img, centre, (max(1, int(round(axes[0]))), max(1, int(round(axes[1])))), angle, 0, 360,
                (40, 40, 220), 2)
    cv2.circle(img, centre, 4, (40, 40, 220), -1)
    cv2.putText(img, caption, (6, HEIGHT - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1)
    title = f"view {self.view_name}  x right, z down, 1 m grid" + ("  black: truth" if len(self.truth) else "")
    cv2.putText(img, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1)
    return img

  def _tile(self, image: Optional[np.ndarray], node: int) -> np.ndarray:
    tile = np.full((self.tile_h, TILE_W, 3), 40, np.uint8)
    if image is not None:
      bgr = np.asarray(image)
      bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR) if bgr.ndim == 2 else cv2.cvtColor(bgr, cv2.COLOR_RGB2BGR)
      h, w = bgr.shape[:2]
      scale = min(self.tile_h / h, TILE_W / w)
      nh, nw = max(1, int(h * scale)), max(1, int(w * scale))
      y, x = (self.tile_h - nh) // 2, (TILE_W - nw) // 2
      tile[y:y + nh, x:x + nw] = cv2.resize(bgr, (nw, nh), interpolation=cv2.INTER_AREA)
    else:
      cv2.putText(tile, "no image", (TILE_W // 2 - 36, self.tile_h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                  (200, 200, 200), 1)
    colour = NODE_COLOURS[(node - 1) % len(NODE_COLOURS)]
    cv2.putText(tile, f"node {node}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 2)
    return tile

  def add(self, images: Sequence[Optional[np.ndarray]], mean_cm, cov_cm2, truth_cm, caption: str) -> None:
    """One video frame: `images` per node (RGB (H, W, 3) or grey (H, W) uint8, or None), the estimate's
    mean (2,) cm and covariance (2, 2) cm^2, the ground truth (2,) cm or None, and a caption line."""
    column = np.concatenate([self._tile(images[k], k + 1) for k in range(self.num_nodes)], axis=0)
    frame = np.concatenate([column, self._map(mean_cm, cov_cm2, truth_cm, caption)[:column.shape[0]]], axis=1)
    self.writer.write(frame)
    self.frames += 1

  def close(self) -> None:
    self.writer.release()
