"""Node poses for deployment: the `--poses` JSON file, its validation, and the pose arrays the model takes.

A poses file places the nodes of one recording (docs/DEPLOY.md):

  {"nodes": [
     {"node": 1, "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "position": [1.9, 0.8, -0.4]},
     {"node": 2, "quaternion": [0.0, 0.38268, 0.0, 0.92388], "position": [-1.2, 1.1, 1.5]},
     {"node": 3, "rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1], "position": [0.3, 0.9, 2.2]}]}

- `node` is the N of the recording's `node_N` directory, each of 1..num_nodes exactly once;
- `rotation` is the global->local rotation R (a global point p is seen by the node at R (p - T)), the
  matrix GDTM's mocap stores, nested 3x3 or 9 row-major numbers; or `quaternion`, the scalar-last
  [qx, qy, qz, qw] of that same R (either sign);
- `position` is T in metres in the mocap frame (y vertical, the ground plane x-z).

The model was trained on `pose.pose7` of R, whose quaternion sign follows scipy's rule, so a given quaternion
is turned into R and the model's pose vector recomputed from it: q and -q place a node alike. Every mistake is
one `ValueError` line naming the file, the entry and what was expected.

Shape letters: N nodes.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Sequence

import numpy as np

from flexloc_jax import pose as pose_lib

# A node further than this from the mocap origin is a unit mistake (GDTM's arena spans about 3 m x 3.6 m;
# a position in centimetres lands here), not a room.
MAX_POSITION_M = 100.0
_NODE_KEYS = {"node", "rotation", "quaternion", "position"}


@dataclasses.dataclass(frozen=True)
class NodePoses:
  """One placement of the nodes: rotation (N, 3, 3) float64 global->local, position_m (N, 3) float64, in
  node order 1..N; `source` says where it came from (a file, the recording's mocap, the caller)."""
  rotation: np.ndarray
  position_m: np.ndarray
  source: str = "given"

  @property
  def num_nodes(self) -> int:
    return int(self.rotation.shape[0])

  def arrays(self) -> dict:
    """The batch keys of these poses without the batch axis: pose7 (N, 7), node_rot (N, 3, 3), node_pos
    (N, 3) cm, float32, computed as the cache computes them (flexloc_jax.data.pipeline)."""
    return pose_arrays(self.rotation, self.position_m * 100.0)

  def to_json(self) -> dict:
    """The poses-file document of these poses (rotation as a nested 3x3)."""
    return {"nodes": [{"node": k + 1, "rotation": self.rotation[k].tolist(), "position": self.position_m[k].tolist()}
                      for k in range(self.num_nodes)]}


def pose_arrays(rotation: np.ndarray, position_cm: np.ndarray) -> dict:
  """pose7 (N, 7), node_rot (N, 3, 3), node_pos (N, 3) cm, float32, from R (N, 3, 3) and T (N, 3) cm in
  float64: the pipeline's `pose7(R, T_cm / 100)` (quaternion in float64, scipy's sign), so a recording's own
  poses give the model the bits its cached test split gives it."""
  rotation = np.asarray(rotation, np.float64)
  position_cm = np.asarray(position_cm, np.float64)
  return {"pose7": np.asarray(pose_lib.pose7(rotation, position_cm / 100.0), np.float32),
          "node_rot": rotation.astype(np.float32), "node_pos": position_cm.astype(np.float32)}


def _numbers(value, size: int, where: str, what: str) -> np.ndarray:
  """`value` as `size` finite float64 numbers (a nested list is flattened), else a one-line ValueError."""
  try:
    a = np.asarray(value, np.float64)
  except (TypeError, ValueError):
    raise ValueError(f"{where}: '{what}' is not a list of numbers: {value!r}") from None
  if a.dtype == object or a.size != size or (a.ndim > 1 and a.shape != (3, 3)):
    raise ValueError(f"{where}: '{what}' expected {size} numbers, got shape {a.shape}")
  if isinstance(value, (str, bytes)) or not np.all(np.isfinite(a)):
    raise ValueError(f"{where}: '{what}' must be finite numbers, got {value!r}")
  return a.reshape(size)


def _node_entry(entry, k: int, where: str) -> tuple[int, np.ndarray, np.ndarray]:
  """(node number, R (3, 3), T (3,) m) of `nodes[k]`, validated."""
  at = f"{where}: nodes[{k}]"
  if not isinstance(entry, dict):
    raise ValueError(f"{at}: expected an object with 'node', 'rotation' or 'quaternion', and 'position'")
  unknown = sorted(set(entry) - _NODE_KEYS)
  if unknown:
    raise ValueError(f"{at}: unknown field(s) {unknown}; expected 'node', 'rotation' or 'quaternion', 'position'")
  node = entry.get("node")
  if isinstance(node, bool) or not isinstance(node, int):
    raise ValueError(f"{at}: 'node' expected the integer N of the recording's node_N directory, got {node!r}")
  at = f"{at} (node {node})"
  if ("rotation" in entry) == ("quaternion" in entry):
    raise ValueError(f"{at}: give exactly one of 'rotation' (3x3 global->local) and 'quaternion' "
                     "([qx, qy, qz, qw] of that rotation)")
  try:
    if "rotation" in entry:
      rot = _numbers(entry["rotation"], 9, at, "rotation").reshape(3, 3)
      pose_lib.check_rotation(rot, name=f"{at}: 'rotation'")
    else:
      rot = pose_lib.quat_to_matrix(_numbers(entry["quaternion"], 4, at, "quaternion"))
  except pose_lib.PoseError as e:
    msg = str(e) if str(e).startswith(at) else f"{at}: {e}"
    raise ValueError(msg) from None
  if "position" not in entry:
    raise ValueError(f"{at}: missing 'position' ([x, y, z] in metres)")
  pos = _numbers(entry["position"], 3, at, "position")
  far = float(np.abs(pos).max())
  if far > MAX_POSITION_M:
    raise ValueError(f"{at}: 'position' {pos.tolist()} is {far:g} m from the origin (at most {MAX_POSITION_M:g} "
                     "expected); positions are in metres, not centimetres")
  return node, rot, pos


def parse_poses(doc, num_nodes: int, where: str = "poses") -> NodePoses:
  """The NodePoses of a poses document (module docstring) for a model of `num_nodes` nodes."""
  if not isinstance(doc, dict) or "nodes" not in doc:
    raise ValueError(f"{where}: expected a JSON object {{\"nodes\": [...]}} with one entry per node, got "
                     f"{type(doc).__name__}")
  unknown = sorted(set(doc) - {"nodes", "name"})
  if unknown:
    raise ValueError(f"{where}: unknown top-level field(s) {unknown}; expected 'nodes' (and an optional 'name')")
  nodes = doc["nodes"]
  if not isinstance(nodes, list):
    raise ValueError(f"{where}: 'nodes' expected a list of node entries, got {type(nodes).__name__}")
  seen = {}
  for k, entry in enumerate(nodes):
    node, rot, pos = _node_entry(entry, k, where)
    if node in seen:
      raise ValueError(f"{where}: node {node} is given twice (nodes[{seen[node][0]}] and nodes[{k}])")
    seen[node] = (k, rot, pos)
  want = list(range(1, num_nodes + 1))
  if sorted(seen) != want:
    raise ValueError(f"{where}: the model takes nodes {want} (node_1..node_{num_nodes}); the file gives "
                     f"{sorted(seen)}")
  rot = np.stack([seen[n][1] for n in want])
  pos = np.stack([seen[n][2] for n in want])
  return NodePoses(rot, pos, source=where)


def load_poses(path: str, num_nodes: int) -> NodePoses:
  """The NodePoses of the poses file at `path` (one-line ValueError / FileNotFoundError on any mistake)."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"--poses={path}: no such file")
  try:
    with open(path) as fh:
      doc = json.load(fh)
  except UnicodeDecodeError as e:
    raise ValueError(f"{path}: not a JSON text file ({e.reason})") from None
  except json.JSONDecodeError as e:
    raise ValueError(f"{path}: not valid JSON (line {e.lineno} column {e.colno}: {e.msg})") from None
  return parse_poses(doc, num_nodes, where=path)


def as_poses(poses, num_nodes: int) -> NodePoses:
  """NodePoses from any of: a NodePoses; a poses-file path; a poses document (dict); or a sequence with
  one (rotation (3, 3) or quaternion (4,), position (3,) m) pair per node, in node order."""
  if isinstance(poses, NodePoses):
    if poses.num_nodes != num_nodes:
      raise ValueError(f"poses: {poses.num_nodes} nodes given; the model takes {num_nodes}")
    return poses
  if isinstance(poses, (str, os.PathLike)):
    return load_poses(os.fspath(poses), num_nodes)
  if isinstance(poses, dict):
    return parse_poses(poses, num_nodes)
  if not isinstance(poses, Sequence):
    raise ValueError(f"poses: expected a poses file, a poses dict or (rotation, position) pairs, got "
                     f"{type(poses).__name__}")
  entries = []
  for k, pair in enumerate(poses):
    if not isinstance(pair, (tuple, list)) or len(pair) != 2:
      raise ValueError(f"poses[{k}]: expected a (rotation or quaternion, position) pair")
    rot_or_quat, position = pair
    key = "quaternion" if np.size(rot_or_quat) == 4 else "rotation"
    entries.append({"node": k + 1, key: np.asarray(rot_or_quat, np.float64).tolist(),
                    "position": np.asarray(position, np.float64).tolist()})
  return parse_poses({"nodes": entries}, num_nodes)


def describe(poses: NodePoses) -> list:
  """[{node, position_m, facing_deg}] for reports: where each node stands and the compass direction its
  optical axis (local +z) points in on the ground plane (degrees from +x towards +z)."""
  out = []
  for k in range(poses.num_nodes):
    fwd = poses.rotation[k].T @ np.array([0.0, 0.0, 1.0])
    out.append({"node": k + 1, "position_m": [round(float(c), 4) for c in poses.position_m[k]],
                "facing_deg": round(math.degrees(math.atan2(fwd[2], fwd[0])), 2)})
  return out
