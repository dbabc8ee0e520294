"""Load torchvision ResNet-18 state dicts (ImageNet weights) into our Flax ResNet18.

  >>> variables = load_resnet18_into(variables, "resnet18.safetensors", ("camera_backbone", "depth_backbone"))

Files: `.safetensors` is read with numpy alone (the format is an 8-byte header length, a JSON header and
raw little-endian tensors); `.pth`/`.pt` needs torch (`pip install -e '.[torch]'`). No weights are ever
downloaded: the user supplies the file.

Mapping (torchvision -> ours): `conv*.weight` (O, I, kh, kw) -> `kernel` (kh, kw, I, O); BatchNorm
`weight/bias` -> params `scale/bias`, `running_mean/running_var` -> batch_stats `mean/var`;
`layerS.B.downsample.{0,1}` -> `layerS_B/downsample_{conv,bn}`; `fc.*` and `num_batches_tracked` are
ignored. Under CLN the blocks' bn1/bn2 do not exist, so their ImageNet affine is discarded, as the
reference does when it swaps them for conditional norms.
"""
from __future__ import annotations

import json
import os
import struct

import flax
import numpy as np

_ST_DTYPES = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "I64": np.int64, "I32": np.int32,
              "BF16": None}


def read_safetensors(path: str) -> dict:
  """{name: np.ndarray} from a .safetensors file (numpy only)."""
  with open(path, "rb") as fh:
    raw = fh.read()
  if len(raw) < 8:
    raise ValueError(f"{path}: not a safetensors file (too short)")
  (n,) = struct.unpack("<Q", raw[:8])
  try:
    header = json.loads(raw[8:8 + n])
  except (ValueError, UnicodeDecodeError):
    raise ValueError(f"{path}: not a safetensors file (bad header)") from None
  out = {}
  base = 8 + n
  for name, info in header.items():
    if name == "__metadata__":
      continue
    dtype = _ST_DTYPES.get(info["dtype"])
    if dtype is None:
      raise ValueError(f"{path}: tensor {name} has unsupported dtype {info['dtype']}")
    start, end = info["data_offsets"]
    arr = np.frombuffer(raw[base + start: base + end], dtype=dtype)
    out[name] = arr.reshape(info["shape"]).astype(np.float32 if arr.dtype.kind == "f" else arr.dtype)
  return out


def read_state_dict(path: str) -> dict:
  """{name: np.ndarray} from a torchvision-format state dict (.safetensors, or .pth/.pt with torch)."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: weights file not found")
  if path.endswith(".safetensors"):
    return read_safetensors(path)
  try:
    import torch
  except ImportError:
    raise ValueError(f"{path}: reading .pth needs torch (pip install -e '.[torch]'), or convert the file "
                     "to .safetensors") from None
  sd = torch.load(path, map_location="cpu", weights_only=True)
  if isinstance(sd, dict) and "state_dict" in sd:
    sd = sd["state_dict"]
  return {k: v.detach().cpu().numpy() for k, v in sd.items()}


def _flax_name(torch_key: str):
  """torchvision key -> (collection, path tuple) in our ResNet18, or None when ignored."""
  parts = torch_key.split(".")
  if parts[0] == "fc" or parts[-1] == "num_batches_tracked":
    return None
  leaf = parts[-1]
  if parts[0].startswith("layer"):
    module = [f"{parts[0]}_{parts[1]}"]
    rest = parts[2:-1]
    if rest[0] == "downsample":
      module.append("downsample_conv" if rest[1] == "0" else "downsample_bn")
    else:
      module.append(rest[0])
  else:
    module = [parts[0]]
  is_conv = module[-1].startswith("conv") or module[-1] == "downsample_conv"
  if is_conv:
    return ("params", tuple(module) + ("kernel",)) if leaf == "weight" else None
  return {"weight": ("params", tuple(module) + ("scale",)), "bias": ("params", tuple(module) + ("bias",)),
          "running_mean": ("batch_stats", tuple(module) + ("mean",)),
          "running_var": ("batch_stats", tuple(module) + ("var",))}.get(leaf)


def load_resnet18_into(variables: dict, path: str, backbones) -> dict:
  """Returns `variables` with every listed backbone's ResNet-18 parameters/statistics from `path`.

  Every conv and BatchNorm of our backbone must be present in the file with a matching shape; a
  missing key or shape mismatch (e.g. a width multiplier other than 64) raises a one-line ValueError.
  """
  sd = read_state_dict(path)
  variables = flax.core.unfreeze(jax_to_numpy(variables))
  for backbone in backbones:
    filled = set()
    for key, value in sd.items():
      target = _flax_name(key)
      if target is None:
        continue
      collection, sub = target
      node = variables[collection].get(backbone)
      for name in sub[:-1]:
        node = None if node is None else node.get(name)
      if node is None:
        continue  # e.g. a block bn1/bn2 that CLN replaced
      if sub[-1] == "kernel":
        value = np.transpose(value, (2, 3, 1, 0))
      have = node[sub[-1]]
      if tuple(have.shape) != tuple(value.shape):
        raise ValueError(f"{path}: {key} has shape {tuple(value.shape)}, the model's {backbone}/"
                         f"{'/'.join(sub)} needs {tuple(have.shape)} (is model.resnet_width 64?)")
      node[sub[-1]] = np.asarray(value, have.dtype)
      filled.add((collection,) + sub)
    for collection in ("params", "batch_stats"):
      for p in flax.traverse_util.flatten_dict(variables[collection].get(backbone, {})):
        if (collection,) + p not in filled:
          raise ValueError(f"{path}: no tensor for {backbone}/{'/'.join(p)} ({collection})")
  return variables


def jax_to_numpy(tree):
  import jax
  return jax.tree.map(np.asarray, tree)
