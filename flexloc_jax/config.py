"""Shared config builder: every file in configs/ calls `get_config(variant, arg)`.

The variant is a pose conditioning of the FlexLoc model (none, condconv, cln, condconv+cln, pose_token,
cross_attention) or 'late', the late-fusion model. The `arg` after the colon in `--config=configs/cln.py:SIZE`
picks the size:
  tiny   tests, seconds: small images, depth-1 transformers, narrow ResNet.
  cpu    (default) the synthetic benchmark on a 2-core machine, minutes.
  paper  exactly the reference architecture (docs/ARCHITECTURE.md) at full input size.

Every field carries a comment; nothing below is a hidden constant elsewhere in the code. Values that follow
from other fields (which encoders may be skipped, transformer widths) are derived where they are used
(models/spec.py), so a command-line override of one field changes what depends on it. Why a default is what
it is, with the measurement behind it, is in docs/ (FINDINGS.md, PERFORMANCE.md).
"""
from __future__ import annotations

import json
import os

import ml_collections

SIZES = ("tiny", "cpu", "paper")
CONDITIONINGS = ("none", "condconv", "cln", "condconv+cln", "pose_token", "cross_attention")
VARIANTS = CONDITIONINGS + ("late",)  # What configs/*.py name: a conditioning of FlexLoc, or the late model.


def parse_arg(arg: str | None) -> str:
  """Returns the size named by the config-file argument (default `cpu`)."""
  size = (arg or "cpu").strip() or "cpu"
  if size not in SIZES:
    raise ValueError(f"config argument: unknown size {size!r}; expected one of {', '.join(SIZES)}")
  return size


def key_comments() -> dict:
  """{'section.key': comment} for every field this file sets, read from its source, so that bin/train
  --print_config shows the comments written here (the one place they are kept). A field's comment is its
  inline comment with the comment lines indented under it, else the comment block right above it."""
  import ast
  import inspect
  import io
  import sys
  import tokenize
  src = inspect.getsource(sys.modules[__name__])
  lines = src.splitlines()
  inline = {}  # line number -> (column, text) of a comment after code
  for tok in tokenize.generate_tokens(io.StringIO(src).readline):
    if tok.type == tokenize.COMMENT and lines[tok.start[0] - 1][:tok.start[1]].strip():
      inline[tok.start[0]] = (tok.start[1], tok.string[1:].strip())

  def comment_only(n: int):  # (column, text) of line n when it holds a comment alone
    text = lines[n - 1] if 0 < n <= len(lines) else ""
    return (len(text) - len(text.lstrip()), text.strip()[1:].strip()) if text.strip().startswith("#") else None

  def comment(node) -> str:
    own = [inline[n] for n in range(node.lineno, node.end_lineno + 1) if n in inline]
    if own:
      parts, n = [t for _, t in own], node.end_lineno + 1
      while (c := comment_only(n)) and c[0] > node.col_offset:  # continued under the code, not a new block
        parts.append(c[1])
        n += 1
    else:
      parts, n = [], node.lineno - 1
      while (c := comment_only(n)) and c[0] == node.col_offset:
        parts.insert(0, c[1])
        n -= 1
    return " ".join(parts)

  funcs = {f.name: f for f in ast.parse(src).body if isinstance(f, ast.FunctionDef)}
  sections = {"get_config": ""}  # function -> section, from get_config's `c.data = _data(size)` lines
  for node in ast.walk(funcs["get_config"]):
    if (isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Attribute)
        and isinstance(node.value, ast.Call) and isinstance(node.value.func, ast.Name)):
      sections[node.value.func.id] = node.targets[0].attr
  out = {}
  for name, section in sections.items():
    for node in ast.walk(funcs[name]):
      if not (isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Attribute)):
        continue
      if isinstance(node.value, ast.Call) and getattr(node.value.func, "id", "") in sections:
        continue  # a section, not a field
      out[f"{section}.{node.targets[0].attr}".lstrip(".")] = comment(node)
  return out


def describe(config: ml_collections.ConfigDict) -> str:
  """Every key of `config` as `key = value  # comment`, one a line (bin/train --print_config): the names the
  `--config.key=value` flags take, the values this run would use and what each one means."""
  comments = key_comments()
  rows = []

  def walk(prefix: str, node) -> None:
    for key in node.keys():
      value, name = node[key], f"{prefix}{key}"
      if isinstance(value, ml_collections.ConfigDict):
        walk(f"{name}.", value)
      else:
        rows.append((f"{name} = {value!r}", comments.get(name, "")))

  walk("", config)
  width = max(len(r) for r, _ in rows)
  return "\n".join(f"{r:<{width}}  # {c}" if c else r for r, c in rows)


def variant_name(config) -> str:
  """The variant a config is of: 'late' for the late-fusion model, else its conditioning."""
  return "late" if config.model.name == "late" else config.model.conditioning


def get_config(variant: str, arg: str | None = None) -> ml_collections.ConfigDict:
  """Builds the full config for one variant (VARIANTS) at the size named by `arg`."""
  if variant not in VARIANTS:
    raise ValueError(f"variant {variant!r}: expected one of {VARIANTS}")
  size = parse_arg(arg)
  c = ml_collections.ConfigDict()
  c.size = size                      # tiny | cpu | paper; set by the config argument.
  c.seed = 0                         # Model init, dropout and modality-dropout rng seed.
  c.data = _data(size)
  c.model = _model(variant, size)
  c.train = _train(variant, size)
  c.pretrain = _pretrain(size)
  c.sharding = _sharding()
  return c


def _data(size: str) -> ml_collections.ConfigDict:
  d = ml_collections.ConfigDict()
  d.root = f"data/synthetic-{size}"  # Directory with train/ val/ test/ GDTM splits (real or synthetic).
  d.simulate_if_missing = True       # If `root` is absent, simulate the synthetic dataset of `size` first.
  d.sim_preset = size                # Simulator preset used when simulating (tiny | cpu | paper).
  d.sim_seed = 0                     # Simulator seed used when simulating.
  d.sim_placement = "sectors"        # Simulator node placement (sectors | uniform: sim/simulate.py PLACEMENTS).
  d.sim_one_train_placement = False  # Simulate every train view at the first one's placement (repeated trials
                                     # of one viewpoint: the train split is one view; val and test unchanged).
  d.cache_dir = ""                   # Preprocessed cache location; "" means `<root>/.cache`.
  d.num_nodes = 3                    # Sensor nodes per view (GDTM node_1..node_3).
  d.modalities = ("camera", "depth", "audio", "radar")  # Order of the M axis everywhere (reference order).
  d.camera_hw = {"tiny": (32, 56), "cpu": (64, 112), "paper": (270, 480)}[size]  # Camera input (H, W).
  d.depth_hw = {"tiny": (24, 32), "cpu": (48, 64), "paper": (120, 160)}[size]    # Depth input (H, W).
  d.radar_hw = (256, 16)             # Range-Doppler map (range bins, Doppler bins).
  d.audio_channels = 4               # Raw microphones (respeaker columns 1..4).
  d.audio_len = 1056                 # Samples per 66 ms frame at 16 kHz (shorter chunks right-padded).
  d.radar_mean = 4353.0              # Radar scaling: (x - mean) / std, GDTM's own loader constants.
  d.radar_std = 705.0                # Radar scaling std (with radar_mean).
  # Forward fill (docs/DATA.md, "Poses and frames"): a stream's latest sample stands in for at most this many
  # ms; past that the (node, modality) is masked and counted. 330 = 5 frames of GDTM's 66 ms grid: longer than
  # the slowest stream's sample period (the radar's ~4 Hz, 250 ms) by a frame, so a stream stored at its own
  # rate and a skipped sample are held, while a stream that stopped, or whose clock is off, is masked within
  # a third of a second. inf holds without limit (the reference cacher).
  d.max_fill_ms = 330.0
  d.min_sensor_fraction = 0.9        # A split in which fewer frames than this have any sensor is refused (node
                                     # clocks off from mocap, streams stopped); GDTM's nodes record throughout.
  # Training on part of the train split (the paper's motivation study: one view). Validation and test
  # splits are unaffected; the backbone pretraining stage sees only the trained frames.
  d.train_views = ()                 # Train views trained on: () all; else indices within the train split
                                     # or view names, e.g. (0,) or ("train00",).
  d.train_fraction = 1.0             # Per trained view, the first fraction of its frames (time order) trained
                                     # on; the rest is held out: bin/evaluate --split=heldout evaluates it.
  d.select_fraction = 0.0            # > 0: per trained view, the next fraction of its frames after the trained
                                     # ones is the validation split (model selection on the trained views, for
                                     # a run that must not select on unseen views); held out: the rest.
  d.holdout_block_s = 0.0            # > 0: the cuts above apply to a view's blocks of this many seconds, in a
                                     # random order fixed per view, instead of to its frames in time order, so
                                     # that the held-out frames are spread over the recording, not its end.
  return d


def _model(variant: str, size: str) -> ml_collections.ConfigDict:
  m = ml_collections.ConfigDict()
  paper = size == "paper"
  m.name = "late" if variant == "late" else "flexloc"  # flexloc (early fusion) | late (late-fusion baseline)
  m.conditioning = "none" if variant == "late" else variant  # flexloc only: none | condconv | cln |
                                     # condconv+cln | pose_token | cross_attention
  # Camera and depth backbones (two separate copies): the reference's ResNet-18, a small CNN, or an
  # all-transformer ViT over image patches (the paper also evaluates transformer backbones).
  m.image_backbone = "cnn" if size == "cpu" else "resnet18"  # resnet18 | cnn (SmallCNN) | vit (ImageViT)
  m.cnn_widths = (16, 32, 64, 64)    # SmallCNN: channels of its 3x3 stride-2 convs (cpu camera 64x112 -> 4x7).
  m.cnn_features = 128               # SmallCNN: output feature width (dense layer over the flattened map).
  # SmallCNN norm: batch | layer (per-sample LN over H, W, C, no affine). Under CLN the pose's scalar pair
  # modulates it: 'batch' is a conditional BatchNorm, the early model's backbone at the (0, 0) pair, with the
  # same pretrained weights; 'layer' is the reference's ResNet form, ConditionalLN((1,1,1)) (docs/FINDINGS.md).
  m.cnn_norm = "batch"
  m.cnn_conv = "auto"                # SmallCNN conv: auto (patches on CPU, xla elsewhere) | patches (shifted
                                     # views + one matmul) | xla (lax.conv); the same parameters.
  m.image_patch = (16, 16)           # ImageViT patch (H, W): cpu camera 64x112 -> 28 tokens, depth 48x64 -> 12.
  m.image_vit_embed_norm = True      # ImageViT: LayerNorm on each embedded patch token.
  m.image_vit_out_norm = True        # ImageViT: BatchNorm on the output feature (see nn/backbones.py ImageViT).
  m.resnet_width = {"tiny": 8, "cpu": 16, "paper": 64}[size]  # Stem width; stages are 1x, 2x, 4x, 8x.
  m.resnet_frozen_stages = 2 if paper else 0  # Frozen: stem + layer1..layerK (reference freezes K=2).
  # Image backbones' BatchNorm batch statistics in training: per node (the reference runs each node's images
  # through its backbone separately: statistics over one node's B samples, running statistics updated once per
  # node) or over all B x N rows at once. Per node at cpu and paper size, as the reference (at cpu size the
  # two gave the same accuracy and step time: docs/FINDINGS.md); tiny keeps the pooled statistics.
  m.batchnorm_per_node = size != "tiny"
  # ResNet-18 conv: auto (winograd on CPU, xla elsewhere: models/spec.py resolve_convs) | winograd (3x3
  # stride-1 convs by Winograd F(4x4 or 2x2, 3x3), the other 3x3 and 1x1 as patch matmuls, the stem's filter
  # gradient a matmul: the faster form on XLA CPU) | xla (XLA's convolution); the same parameters.
  m.resnet_conv = "auto"
  # Transformer backbones (radar ViT, audio encoder).
  m.vit_dim = {"tiny": 16, "cpu": 64, "paper": 128}[size]     # Token width.
  m.vit_depth = {"tiny": 1, "cpu": 2, "paper": 6}[size]       # Blocks.
  m.vit_heads = {"tiny": 2, "cpu": 4, "paper": 8}[size]       # Attention heads.
  m.vit_dim_head = {"tiny": 8, "cpu": 16, "paper": 16}[size]  # Width per head (inner = heads * dim_head).
  m.vit_mlp_ratio = 3                # Feed-forward hidden width = ratio * vit_dim (reference 3x).
  m.dropout = 0.2 if paper else 0.1   # Attention / FF dropout in every transformer.
  m.emb_dropout = 0.2 if paper else 0.1  # Dropout after the patch + position embedding.
  # ViT patch (range, Doppler). Reference: 16x4 -> 64 patches. cpu: 16x16, one token per 16 range bins
  # over all Doppler bins -> 16 tokens (a quarter of the attention and MLP cost).
  m.radar_patch = (16, 16) if size == "cpu" else (16, 4)
  m.audio_window = 88                # Audio window length in samples.
  m.audio_hop = 44                   # Audio hop: (1056 - 88) / 44 + 1 = 23 windows.
  m.audio_pos_len = 65 if paper else 24  # Positional table rows (reference keeps 65, uses 24).
  # Adapters and fusion.
  m.adapter_hidden = {"tiny": 32, "cpu": 128, "paper": 512}[size]  # Adapter hidden width.
  m.token_dim = {"tiny": 32, "cpu": 64, "paper": 256}[size]        # Fusion token width D.
  m.fusion_depth = {"tiny": 1, "cpu": 2, "paper": 3}[size]         # Fusion transformer blocks.
  m.fusion_heads = {"tiny": 2, "cpu": 4, "paper": 8}[size]         # Fusion attention heads.
  m.fusion_dim_head = 16 if size != "tiny" else 8                  # Fusion width per head.
  m.fusion_mlp_ratio = 3             # Fusion feed-forward hidden width = ratio * token_dim.
  # Conditioning networks.
  m.num_kernels = 6                  # CondConv: K kernels -> K tokens per (modality, node).
  m.kernel_size = 5                  # CondConv: S taps, 'same' padding.
  m.hyper_hidden = (64, 128)         # CondConv hypernetwork trunk widths (7 -> 64 -> 128).
  m.pose_expand_hidden = 16          # CLN PoseExpand hidden width (7 -> 16 -> 16 -> 2L).
  m.pose_context_tokens = 4          # cross_attention: tokens the pose is embedded into (the keys attended to).
  # What the conditioning networks are given: 'pose' (each node's pose7) or 'node_id' (a fixed one-hot of the
  # node's index in the pose's 7 slots, whatever the pose): a control that tells what a conditioned model
  # takes from the pose as geometry from what it takes as which node is which.
  m.pose_input = "pose"              # pose | node_id
  # Head.
  m.head_hidden = 0                  # Gaussian head hidden width (two distinct layers); 0 = token_dim.
  m.mean_scale_cm = 200.0            # Mean = (sigmoid - 0.5) * 2 * scale: predictions span +-200 cm.
  # Starting std of the predicted Gaussians (heads.GaussianHead): 0 = the reference's init (std ~0.7 cm, and
  # hundreds of steps of covariance growth before any model uses its inputs: too many for a cpu budget).
  m.cov_init_std_cm = 50.0 if size == "cpu" else 0.0
  m.imagenet_weights = ""            # torchvision ResNet-18 state dict (.safetensors or .pth) for camera/depth.
  # Skip a modality's encoder (lax.cond) when no sample of the batch has it. Convolutional encoders are
  # skipped only where none of their gradients is XLA's convolution (models/spec.py convs_skippable).
  m.skip_dropped = True
  # Late fusion (name 'late'): per-(node, modality) local 3-D Gaussians.
  m.late_mean_scale_cm = (400.0, 250.0, 600.0)  # Local-frame (x, y, z) mean range in cm: nodes 2-3 m out, pitched
                                                # down, see the car up to ~6 m ahead and ~2.5 m below.
  return m


def _train(variant: str, size: str) -> ml_collections.ConfigDict:
  t = ml_collections.ConfigDict()
  cln_only = "cln" in variant and "condconv" not in variant
  t.num_steps = {"tiny": 20, "cpu": 700, "paper": 100_000}[size]  # Total training steps (cpu: the reproduction's).
  t.batch_size = {"tiny": 4, "cpu": 32, "paper": 64}[size]         # Global batch size.
  # Reference: CondConv 5e-4, CLN 5e-5 (for its long schedule). At cpu size every variant uses 5e-4: with 5e-5
  # CLN stayed on the initial plateau far longer than the others (docs/FINDINGS.md).
  t.learning_rate = 5e-5 if cln_only and size != "cpu" else 5e-4
  # Learning-rate multiplier of CLN's PoseExpand networks (cond_expand_*). cpu: 10, for the short schedule
  # (docs/FINDINGS.md). Paper size: the reference's 1.
  t.cln_lr_scale = 10.0 if "cln" in variant and size == "cpu" else 1.0
  # Learning-rate schedule: constant (the reference's) | cosine (decays to lr_final_fraction x the rate over
  # num_steps). cpu: cosine, so that a run within the 2-core budget ends converged (docs/FINDINGS.md).
  t.lr_schedule = "cosine" if size == "cpu" else "constant"
  t.lr_final_fraction = 0.02         # cosine: the last step's rate as a fraction of learning_rate.
  t.mse_weight = 0.05                # Loss = Gaussian NLL + mse_weight * MSE.
  t.modality_keep_prob = 0.5         # Modality dropout: each modality kept with this probability.
  t.per_sample_dropout = False       # Draw the modality dropout per sample instead of per batch.
  t.pose_noise_cm = 0.0              # Train with pose error: Gaussian noise, std per axis in cm, on each sample's
                                     # node positions (flexloc_jax/pose_noise.py); 0: the true poses.
  t.pose_noise_deg = 0.0             # ... and rotation-vector noise, std per axis in degrees, on its node
                                     # rotations (pose7, node_rot, node_pos perturbed together); 0: off.
  t.grad_clip_norm = 0.0             # Global-norm gradient clipping; 0 disables (reference: none).
  t.log_every = {"tiny": 5, "cpu": 50, "paper": 100}[size]     # Steps between progress lines.
  t.eval_every = {"tiny": 10, "cpu": 70, "paper": 2000}[size]  # Steps between validations/checkpoints.
  t.keep_checkpoints = 2             # Latest checkpoints kept (the best is kept in addition).
  t.eval_batch_size = {"tiny": 8, "cpu": 64, "paper": 64}[size]  # Validation / test batch size.
  t.max_grad_norm = 1e9              # Stop when the global gradient norm (before clipping) exceeds this:
                                     # exploding gradients (tiny/cpu runs see ~1e4-1e5); 0 disables.
  t.compute_dtype = "float32"        # Activations' dtype: float32 | bfloat16 (accelerators; params, optimizer
                                     # state, norm statistics and the loss stay float32: docs/ARCHITECTURE.md).
  return t


def _pretrain(size: str) -> ml_collections.ConfigDict:
  # The paper pretrains the mmWave and audio transformer backbones per modality on 5 minutes of one
  # training view before the main training; their weights are then loaded into the model.
  p = ml_collections.ConfigDict()
  p.enabled = True                   # Run the stage before training from scratch (skipped on resume).
  # Backbones pretrained alone. The paper's camera/depth ResNets start from ImageNet weights instead
  # (model.imagenet_weights); at cpu size, with no ImageNet weights for its SmallCNN, they are pretrained
  # here too, the same for every variant.
  p.modalities = ("camera", "depth", "audio", "radar") if size == "cpu" else ("audio", "radar")
  p.view = 0                         # Training view (index within the train split) used.
  p.frames = 4500                    # Frames of that view used (5 min at 15 Hz).
  p.steps = {"tiny": 4, "cpu": 200, "paper": 3000}[size]  # Steps per backbone.
  p.learning_rate = 5e-4             # Adam learning rate of the stage.
  p.cache_dir = ""                   # Where pretrained backbones are cached, keyed by a hash of what they depend
                                     # on; "" = <workdir>/pretrain. Runs sharing it pretrain each backbone once.
  return p


def _sharding() -> ml_collections.ConfigDict:
  # Data parallel over every device of every process (flexloc_jax/runtime/sharding.py): one jitted SPMD
  # program over a device mesh, the batch split over all mesh axes, parameters replicated unless `param_rules`
  # says otherwise. train.batch_size and train.eval_batch_size are global and must divide by the device count.
  # Checkpoints do not depend on these fields: a run may resume or be evaluated on another device count.
  s = ml_collections.ConfigDict()
  s.mesh_axes = ("data",)            # Mesh axis names, from 'data' and 'fsdp'; every axis splits the batch.
  s.mesh_shape = (-1,)               # Devices per mesh axis; one -1 takes all the remaining devices.
  s.param_rules = "replicated"       # Parameter layout (sharding.PARAM_RULES): 'replicated', or 'fsdp' (adapter
                                     # and fusion-encoder kernels split on their largest divisible axis).
  s.param_axis = "data"              # Mesh axis that `param_rules` splits parameters over.
  s.host_devices = -1                # Single-process CPU runs: XLA host devices, one batch shard each (-1: one per
                                     # core, capped to divide the batch sizes; 1: one device).
  return s


def flat_dict(d: dict, prefix: str = "") -> dict:
  """A nested config dict as {"section.key": value} (what resume and variant checks compare)."""
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(flat_dict(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


# ------------------------------------------------------------------------------------ a workdir's config


def _overlay(base: ml_collections.ConfigDict, saved: dict, where: str, path: str) -> None:
  """Writes `saved` values into `base` in place; tuples stay tuples, unknown saved keys are ignored."""
  for key, value in saved.items():
    if key not in base:
      continue  # A field removed since the run: it cannot matter to the current code.
    name = f"{where}.{key}"
    current = base[key]
    try:
      if isinstance(current, ml_collections.ConfigDict):
        if not isinstance(value, dict):
          raise TypeError(f"expected a dict, got {type(value).__name__}")
        _overlay(current, value, name, path)
      elif isinstance(current, tuple):
        base[key] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
      else:
        base[key] = value
    except (TypeError, ValueError) as e:
      raise ValueError(f"{path}: {name}: {e}") from None


def saved_variant(saved: dict) -> str:
  """The variant of a saved config dict. Runs from before `model.name` existed said 'late' as a conditioning;
  such a config is read as the late model with no conditioning (it is rewritten in place)."""
  model = saved["model"]
  if model.get("conditioning") == "late":
    model["conditioning"], model["name"] = "none", "late"
  return "late" if model.get("name") == "late" else model["conditioning"]


def load_config(workdir: str) -> ml_collections.ConfigDict:
  """The run's config: `<workdir>/config.json` over the defaults of its conditioning and size."""
  path = os.path.join(workdir, "config.json")
  if not os.path.isdir(workdir):
    raise FileNotFoundError(f"--workdir={workdir}: no such directory")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: missing (a bin/train workdir holds config.json)")
  try:
    with open(path) as fh:
      saved = json.load(fh)
    variant = saved_variant(saved)
    size = saved["size"]
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise ValueError(f"{path}: not a config written by bin/train ({type(e).__name__}: {e})") from None
  try:
    config = get_config(variant, size)
  except ValueError as e:
    raise ValueError(f"{path}: {e}") from None
  _overlay(config, saved, "config", path)
  return config
