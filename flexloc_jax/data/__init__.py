"""GDTM data: on-disk reader/writer (`gdtm`), cached input pipeline (`pipeline`), batch keys (`batch`), subsets of a split (`subsets`). The synthetic simulator is flexloc_jax/sim/.

The batch contract between the pipeline and the model (host numpy; B batch, N nodes, M modalities):
  camera         uint8   (B, N, Hc, Wc, 3)  RGB, per-image min-max stretched to 0..255, resized to data.camera_hw
  depth          uint8   (B, N, Hd, Wd)     grayscale of the colour-mapped depth JPEG, min-max stretched, data.depth_hw
  audio          float32 (B, N, 4, 1056)    raw mics (respeaker columns 1..4), right zero-padded
  radar          float32 (B, N, 256, 16)    (range_doppler - data.radar_mean) / data.radar_std
  pose7          float32 (B, N, 7)          [qx, qy, qz, qw, px, py, pz], metres (flexloc_jax.pose.pose7)
  node_rot       float32 (B, N, 3, 3)       global->local rotation R
  node_pos       float32 (B, N, 3)          node position T in cm
  modality_mask  bool    (B, N, M)          True where (node, modality) has data; M in data.modalities order
  target         float32 (B, 2)             car (x, z) in cm
  view           int32   (B,)               view index within the split
  frame          int32   (B,)               frame index within the split
  timestamp      int64   (B,)               13-digit ms timestamp
  valid          bool    (B,)               False on padding rows of a final short eval batch
"""

MODALITIES = ("camera", "depth", "audio", "radar")
SPLITS = ("train", "val", "test")  # the split directories of a dataset root
MODALITY_LABELS = {"camera": "camera", "depth": "depth", "audio": "audio", "radar": "mmWave"}  # the paper's names
