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

# safetensors dtype -> little-endian numpy dtype. BF16 has no numpy dtype: it is read as uint16 and widened
# to float32 by a 16-bit shift (bf16 is the top half of a float32), which is exact.
_ST_DTYPES = {"F64": "<f8", "F32": "<f4", "F16": "<f2", "BF16": "<u2", "I64": "<i8", "I32": "<i4",
              "I16": "<i2", "I8": "i1", "U8": "u1", "BOOL": "?"}


def _bf16_to_f32(bits: np.ndarray) -> np.ndarray:
  return (bits.astype(np.uint32) << 16).view(np.float32)


def read_safetensors(path: str) -> dict:
  """{name: np.ndarray} from a .safetensors file (numpy only); floating tensors come back as float32."""
  with open(path, "rb") as fh:
    raw = fh.read()
  if len(raw) < 8:
    raise ValueError(f"{path}: not a safetensors file (too short)")
  (n,) = struct.unpack("<Q", raw[:8])
  if 8 + n > len(raw):
    raise ValueError(f"{path}: not a safetensors file (header length {n} exceeds the file)")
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
    shape = tuple(info["shape"])
    itemsize = np.dtype(dtype).itemsize
    if not 0 <= start <= end <= len(raw) - base or end - start != itemsize * int(np.prod(shape, dtype=np.int64)):
      raise ValueError(f"{path}: tensor {name} has data_offsets {info['data_offsets']} that do not fit "
                       f"shape {list(shape)} of {info['dtype']} (file truncated?)")
    arr = np.frombuffer(raw, dtype=dtype, count=(end - start) // itemsize, offset=base + start).reshape(shape)
    if info["dtype"] == "BF16":
      arr = _bf16_to_f32(arr)
    out[name] = arr.astype(np.float32) if arr.dtype.kind == "f" else arr.astype(arr.dtype.newbyteorder("="))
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
  out = {}
  for k, v in sd.items():
    if not isinstance(v, torch.Tensor):
      continue  # e.g. metadata stored next to the tensors
    v = v.detach().cpu()
    out[k] = (v.float() if v.is_floating_point() else v).numpy()  # bf16/f16 -> f32 (numpy has no bf16)
  return out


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

  Backbones the model lacks (e.g. depth in a camera-only model) are skipped; none present is an error.
  Every conv and BatchNorm of our backbone must be present in the file with a matching shape; a
  missing key or shape mismatch (e.g. a width multiplier other than 64) raises a one-line ValueError.
  """
  sd = read_state_dict(path)
  variables = flax.core.unfreeze(jax_to_numpy(variables))
  present = [b for b in backbones if b in variables.get("params", {})]
  if not present:
    raise ValueError(f"{path}: none of the backbones {tuple(backbones)} is in the model (its params have "
                     f"{sorted(variables.get('params', {}))})")
  for backbone in present:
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
      file_shape = tuple(value.shape)
      if sub[-1] == "kernel":
        if value.ndim != 4:
          raise ValueError(f"{path}: {key} has shape {file_shape}, expected a 4-d conv weight (O, I, kh, kw)")
        value = np.transpose(value, (2, 3, 1, 0))
      have = node[sub[-1]]
      if tuple(have.shape) != tuple(value.shape):
        ours = tuple(have.shape)
        if sub[-1] == "kernel":  # say it in the file's (O, I, kh, kw) layout too
          ours = f"{ours} (kh, kw, I, O), i.e. {(ours[3], ours[2], ours[0], ours[1])} in torch layout"
        raise ValueError(f"{path}: {key} has shape {file_shape}, the model's {backbone}/"
                         f"{'/'.join(sub)} needs {ours} (is model.resnet_width 64?)")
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
