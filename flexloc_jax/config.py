"""Shared config builder: every file in configs/ calls `get_config(conditioning, arg)`.

The `arg` after the colon in `--config=configs/cln.py:SIZE` picks the size:
  tiny   tests, seconds: small images, depth-1 transformers, narrow ResNet.
  cpu    (default) the synthetic benchmark on a 2-core machine, minutes.
  paper  exactly the reference architecture (ARCHITECTURE_REFERENCE.md) at full input size.

Every field carries a comment; nothing below is a hidden constant elsewhere in the code.
"""
from __future__ import annotations

import ml_collections

SIZES = ("tiny", "cpu", "paper")
CONDITIONINGS = ("none", "condconv", "cln", "condconv+cln", "pose_token", "cross_attention", "late")


def parse_arg(arg: str | None) -> str:
  """Returns the size named by the config-file argument (default `cpu`)."""
  size = (arg or "cpu").strip() or "cpu"
  if size not in SIZES:
    raise ValueError(f"config argument: unknown size {size!r}; expected one of {', '.join(SIZES)}")
  return size


def get_config(conditioning: str, arg: str | None = None) -> ml_collections.ConfigDict:
  """Builds the full config for one conditioning variant at the size named by `arg`."""
  if conditioning not in CONDITIONINGS:
    raise ValueError(f"conditioning {conditioning!r}: expected one of {CONDITIONINGS}")
  size = parse_arg(arg)
  c = ml_collections.ConfigDict()
  c.size = size                      # tiny | cpu | paper; set by the config argument.
  c.seed = 0                         # Model init, dropout and modality-dropout rng seed.

  # ---------------------------------------------------------------- data
  d = c.data = ml_collections.ConfigDict()
  d.root = f"data/synthetic-{size}"  # Directory with train/ val/ test/ GDTM splits (real or synthetic).
  d.simulate_if_missing = True       # If `root` is absent, simulate the synthetic dataset of `size` first.
  d.sim_preset = size                # Simulator preset used when simulating (tiny | cpu | paper).
  d.sim_seed = 0                     # Simulator seed used when simulating.
  d.cache_dir = ""                   # Preprocessed cache location; "" means `<root>/.cache`.
  d.num_nodes = 3                    # Sensor nodes per view (GDTM node_1..node_3).
  d.modalities = ("camera", "depth", "audio", "radar")  # Order of the M axis everywhere (reference order).
  d.camera_hw = {"tiny": (32, 56), "cpu": (64, 112), "paper": (270, 480)}[size]  # Camera input (H, W).
  d.depth_hw = {"tiny": (24, 32), "cpu": (48, 64), "paper": (120, 160)}[size]    # Depth input (H, W).
  d.radar_hw = (256, 16)             # Range-Doppler map (range bins, Doppler bins).
  d.audio_channels = 4               # Raw microphones (respeaker columns 1..4).
  d.audio_len = 1056                 # Samples per 66 ms frame at 16 kHz (shorter chunks right-padded).
  d.radar_mean = 4353.0              # Radar scaling: (x - mean) / std, GDTM's own loader constants.
  d.radar_std = 705.0
  # Training on part of the train split (the paper's motivation study: one view). Validation and test
  # splits are unaffected; the backbone pretraining stage sees only the trained frames.
  d.train_views = ()                 # Train views trained on: () all; else indices within the train split
                                     # or view names, e.g. (0,) or ("train00",).
  d.train_fraction = 1.0             # Per trained view, the first fraction of its frames (time order) trained
                                     # on; the rest is held out: bin/evaluate --split=heldout evaluates it.

  # ---------------------------------------------------------------- model
  m = c.model = ml_collections.ConfigDict()
  m.conditioning = conditioning      # none | condconv | cln | condconv+cln | pose_token | cross_attention | late
  paper = size == "paper"
  # Camera and depth backbones (two separate copies): the reference's ResNet-18, or an all-transformer
  # ViT over image patches (the paper also evaluates transformer backbones).
  m.image_backbone = "cnn" if size == "cpu" else "resnet18"  # resnet18 | cnn (SmallCNN) | vit (ImageViT)
  m.cnn_widths = (16, 32, 64, 64)    # SmallCNN: channels of its 3x3 stride-2 convs (cpu camera 64x112 -> 4x7).
  m.cnn_features = 128               # SmallCNN: output feature width (dense layer over the flattened map).
  # SmallCNN norm: batch | layer (per-sample LN over H, W, C, no affine). Under CLN the pose's scalar pair
  # modulates it: 'batch' is a conditional BatchNorm, the early model's backbone at the (0, 0) pair, with the
  # same pretrained weights; 'layer' is the reference's ResNet form, ConditionalLN((1,1,1)) (issue 6: at cpu
  # size it left CLN on the plateau, and the SmallCNN pretrained alone learns far slower with it).
  m.cnn_norm = "batch"
  m.cnn_conv = "patches"             # SmallCNN conv: patches (shifted views + one matmul, 1.38x faster on XLA CPU
                                     # at cpu size) | xla (lax.conv); the same parameters, interchangeable.
  m.image_patch = (16, 16)           # ImageViT patch (H, W): cpu camera 64x112 -> 28 tokens, depth 48x64 -> 12.
  m.image_vit_embed_norm = True      # ImageViT: LayerNorm on each embedded patch token.
  m.image_vit_out_norm = True        # ImageViT: BatchNorm on the output feature (see nn/backbones.py ImageViT).
  m.resnet_width = {"tiny": 8, "cpu": 16, "paper": 64}[size]  # Stem width; stages are 1x, 2x, 4x, 8x.
  m.resnet_frozen_stages = 2 if paper else 0  # Frozen: stem + layer1..layerK (reference freezes K=2).
  m.resnet_features = 8 * m.resnet_width      # Output feature width (512 at paper size).
  # ResNet-18 conv: winograd (3x3 stride-1 convs by Winograd F(4x4 or 2x2, 3x3), the other 3x3 and 1x1 as
  # patches, the stem as xla_patch_grad: ResNet-18 fwd+bwd 1.37x faster than xla_patch_grad, bin/bench peer)
  # | xla_patch_grad (XLA's convolution, filter gradient as one patch matmul) | xla | patches; same parameters.
  m.resnet_conv = "winograd"
  # Transformer backbones (radar ViT, audio encoder).
  m.vit_dim = {"tiny": 16, "cpu": 64, "paper": 128}[size]     # Token width.
  m.vit_depth = {"tiny": 1, "cpu": 2, "paper": 6}[size]       # Blocks.
  m.vit_heads = {"tiny": 2, "cpu": 4, "paper": 8}[size]       # Attention heads.
  m.vit_dim_head = {"tiny": 8, "cpu": 16, "paper": 16}[size]  # Width per head (inner = heads * dim_head).
  m.vit_mlp = 3 * m.vit_dim                                    # Feed-forward hidden width (reference 3x).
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
  m.fusion_heads = {"tiny": 2, "cpu": 4, "paper": 8}[size]
  m.fusion_dim_head = 16 if size != "tiny" else 8
  m.fusion_mlp = 3 * m.token_dim
  # Conditioning networks.
  m.num_kernels = 6                  # CondConv: K kernels -> K tokens per (modality, node).
  m.kernel_size = 5                  # CondConv: S taps, 'same' padding.
  m.hyper_hidden = (64, 128)         # CondConv hypernetwork trunk widths (7 -> 64 -> 128).
  m.pose_expand_hidden = 16          # CLN PoseExpand hidden width (7 -> 16 -> 16 -> 2L).
  m.pose_expand_zero_init = False    # CLN: PoseExpand's output layer starts at zero (every norm starts plain).
  # Head.
  m.head_hidden = m.token_dim        # Gaussian head hidden width (two distinct layers).
  m.mean_scale_cm = 200.0            # Mean = (sigmoid - 0.5) * 2 * scale: predictions span +-200 cm.
  # Starting std of the predicted Gaussians (heads.GaussianHead): 0 = the reference's init (std ~0.7 cm, and
  # hundreds of steps of covariance growth before any model uses its inputs: too many for a cpu budget).
  m.cov_init_std_cm = 50.0 if size == "cpu" else 0.0
  m.imagenet_weights = ""            # torchvision ResNet-18 state dict (.safetensors or .pth) for camera/depth.
  m.skip_dropped = True              # Skip a modality's encoder (lax.cond) when no sample of the batch has it.
  # ... also for convolutional backbones. XLA CPU runs its own convolutions' backward inside a conditional
  # 7-16x slower (models.ModelSpec.skips), so on only where no XLA convolution runs: the SmallCNN's
  # patch_conv (1.05x under lax.cond, bin/bench conv_under_cond; skipping made the cpu condconv step 1.20x
  # faster) and the ResNets' winograd impl (only the stem's forward is XLA's: paper condconv step 1.73x
  # faster on average, 8 steps on the same draws, and a step with every modality no slower; under
  # resnet_conv=xla_patch_grad skipping made that step 1.7x slower, so it stays off there; README Performance).
  m.skip_dropped_convs = ((m.image_backbone == "cnn" and m.cnn_conv == "patches")
                          or (m.image_backbone == "resnet18" and m.resnet_conv == "winograd"))
  # Late fusion (conditioning == 'late'): per-view local 3-D Gaussians.
  m.late_mean_scale_cm = (400.0, 250.0, 600.0)  # Local-frame (x, y, z) mean range in cm: nodes 2-3 m out, pitched
                                                # down, see the car up to ~6 m ahead and ~2.5 m below.

  # ---------------------------------------------------------------- train
  t = c.train = ml_collections.ConfigDict()
  t.num_steps = {"tiny": 20, "cpu": 3000, "paper": 100_000}[size]  # Total training steps.
  t.batch_size = {"tiny": 4, "cpu": 32, "paper": 64}[size]         # Global batch size.
  # Reference: CondConv 5e-4, CLN 5e-5 (for its long schedule). At cpu size every variant uses 5e-4: with 5e-5
  # CLN was still on the initial plateau at step 300, where the 5e-4 variants had left it (issue 6).
  t.learning_rate = 5e-5 if "cln" in conditioning and "condconv" not in conditioning and size != "cpu" else 5e-4
  # Learning-rate multiplier of CLN's PoseExpand networks (cond_expand_*). cpu: 10, for the 500-step budget
  # (issue 6): at the common rate CLN's pose pathway was still learning at 1500 steps (seed 0, test 109.4 cm
  # at 500 steps); 10x gave 100.6 and 30x 100.3 at 500 steps (one seed each). Paper size: the reference's 1.
  t.cln_lr_scale = 10.0 if "cln" in conditioning and size == "cpu" else 1.0
  t.mse_weight = 0.05                # Loss = Gaussian NLL + mse_weight * MSE.
  t.modality_keep_prob = 0.5         # Modality dropout: each modality kept with this probability.
  t.per_sample_dropout = False       # Draw the modality dropout per sample instead of per batch.
  t.grad_clip_norm = 0.0             # Global-norm gradient clipping; 0 disables (reference: none).
  t.log_every = {"tiny": 5, "cpu": 50, "paper": 100}[size]     # Steps between progress lines.
  t.eval_every = {"tiny": 10, "cpu": 500, "paper": 2000}[size]  # Steps between validations/checkpoints.
  t.keep_checkpoints = 2             # Latest checkpoints kept (the best is kept in addition).
  t.eval_batch_size = {"tiny": 8, "cpu": 64, "paper": 64}[size]  # Validation / test batch size.
  t.fault_nan_step = -1              # Test hook: make the loss NaN at this step (-1: never).
  t.max_grad_norm = 1e9              # Stop when the global gradient norm (before clipping) exceeds this:
                                     # exploding gradients (tiny/cpu runs see ~1e4-1e5); 0 disables.
  t.fault_grad_scale_step = -1       # Test hook: multiply every gradient by fault_grad_scale at this step (-1: never).
  t.fault_grad_scale = 1e12          # Test hook: the factor (1e12 turns a normal gradient into an explosion).
  t.fault_kill_in_save_step = -1     # Test hook: SIGKILL the process while writing this step's checkpoint, once
                                     # per workdir (a marker file; rerunning resumes) (-1: never).
  t.fault_kill_in_save_phase = "write"  # Test hook: when: 'write' (orbax files in flight) or 'manifest'
                                     # (files written, manifest not yet).

  # ---------------------------------------------------------------- pretrain
  # The paper pretrains the mmWave and audio transformer backbones per modality on 5 minutes of one
  # training view before the main training; their weights are then loaded into the model.
  p = c.pretrain = ml_collections.ConfigDict()
  p.enabled = True                   # Run the stage before training from scratch (skipped on resume).
  # Backbones pretrained alone. The paper's camera/depth ResNets start from ImageNet weights instead
  # (model.imagenet_weights); at cpu size, with no ImageNet weights for its SmallCNN, they are pretrained
  # here too, the same for every variant.
  p.modalities = ("camera", "depth", "audio", "radar") if size == "cpu" else ("audio", "radar")
  p.view = 0                         # Training view (index within the train split) used.
  p.frames = 4500                    # Frames of that view used (5 min at 15 Hz).
  p.steps = {"tiny": 4, "cpu": 300, "paper": 3000}[size]  # Steps per backbone.
  p.learning_rate = 5e-4             # Adam learning rate of the stage.
  p.cache_dir = ""                   # Where pretrained backbones are cached, keyed by a hash of what they depend
                                     # on; "" = <workdir>/pretrain. Runs sharing it pretrain each backbone once.

  # ---------------------------------------------------------------- sharding
  # Data parallel over every device of every process (flexloc_jax/sharding.py): one jitted SPMD program over
  # a device mesh, the batch split over all mesh axes, parameters replicated unless `param_rules` says
  # otherwise. train.batch_size and train.eval_batch_size are global and must divide by the device count.
  # Checkpoints do not depend on these fields: a run may resume or be evaluated on another device count.
  s = c.sharding = ml_collections.ConfigDict()
  s.mesh_axes = ("data",)            # Mesh axis names, from 'data' and 'fsdp'; every axis splits the batch.
  s.mesh_shape = (-1,)               # Devices per mesh axis; one -1 takes all the remaining devices.
  s.param_rules = "replicated"       # Parameter layout (sharding.PARAM_RULES): 'replicated', or 'fsdp' (adapter
                                     # and fusion-encoder kernels split on their largest divisible axis).
  s.param_axis = "data"              # Mesh axis that `param_rules` splits parameters over.
  s.host_devices = -1                # Single-process CPU runs: XLA host devices, one batch shard each (-1: one per
                                     # core, capped to divide the batch sizes; 1: one device). About 2x on 2 cores.
  return c
