"""Parts of a split: the frames a run trains on (`data.train_views`, `data.train_fraction`), the frames it selects
its checkpoint on (`data.select_fraction`), the frames it holds out, and `SubsetSplit`, a view of a cached split
restricted to some frames (also the pretraining stage's)."""
from __future__ import annotations

import collections.abc

import numpy as np


class SubsetSplit:
  """A view of a CachedSplit restricted to some frame indices (the pretraining stage, data.train_views).

  View ids, `view_names` and `meta` stay those of the whole split; `arrays[name]` holds the subset's rows.
  """

  def __init__(self, split, indices):
    self.split = split
    self.indices = np.asarray(indices, np.int64)
    self.cache_dir = f"{split.cache_dir}[{len(self.indices)} frames]"

  def __len__(self):
    return len(self.indices)

  def get(self, idx, keys=None):
    idx = self.indices[np.asarray(idx)]
    return self.split.get(idx) if keys is None else self.split.get(idx, keys=keys)

  @property
  def arrays(self) -> dict:
    """{name: lazily indexed rows}: `arrays[name]` reads the subset's rows of the split's array."""
    return _SubsetArrays(self.split.arrays, self.indices)

  @property
  def meta(self) -> dict:
    return self.split.meta

  @property
  def view_names(self) -> list:
    return self.split.view_names

  @property
  def num_views(self) -> int:
    return self.split.num_views

  @property
  def modalities(self) -> tuple:
    return self.split.modalities


class _SubsetArrays(collections.abc.Mapping):
  def __init__(self, arrays, indices):
    self._arrays, self._indices = arrays, indices

  def __getitem__(self, name):
    return np.asarray(self._arrays[name][self._indices])

  def __iter__(self):
    return iter(self._arrays)

  def __len__(self):
    return len(self._arrays)


HOLDOUT_BLOCK_SEED = 20240   # The blocks' order (data.holdout_block_s): one fixed draw per view.


def train_view_parts(config, train_split) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(trained rows, selection rows, held-out rows) of the train split under `data.train_views`,
  `data.train_fraction` and `data.select_fraction`.

  The trained views are `data.train_views` (indices within the split or view names; () = all). Each view's
  frames in time order are cut at `train_fraction`: the first part is trained on, the next `select_fraction`
  of its frames form the selection rows (model selection on the trained views, in place of the val views),
  and the rest is held out (bin/evaluate --split=heldout). The end of a view is a time the car may spend
  where its earlier frames rarely had it. With `data.holdout_block_s` > 0 the view is instead cut into blocks
  of that many seconds, and the cuts apply to the blocks in a random order: the held-out frames are then
  spread over the recording, where the car's other passes trained the model. A random order, not every k-th
  block, because a block length commensurate with a lap of the track would hold out the same stretch of track
  on every lap. The defaults train on every row and hold out none.
  """
  d = config.data
  names = list(train_split.view_names)
  view = np.asarray(train_split.arrays["view"][:])
  if not 0 < d.train_fraction <= 1:
    raise ValueError(f"config.data.train_fraction: expected in (0, 1], got {d.train_fraction}")
  select = float(d.get("select_fraction", 0.0))
  if not 0 <= select < 1 - d.train_fraction + 1e-9:  # up to every frame after the trained ones (none held out)
    raise ValueError(f"config.data.select_fraction: expected in [0, 1 - data.train_fraction = "
                     f"{1 - d.train_fraction:g}], got {select}")
  chosen = []
  for v in (d.train_views or range(len(names))):
    if isinstance(v, str) and v in names:
      chosen.append(names.index(v))
    elif isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= v < len(names):
      chosen.append(int(v))
    else:
      raise ValueError(f"config.data.train_views: {v!r} is not a train view (indices 0..{len(names) - 1} or "
                       f"names {', '.join(names)})")
  if d.train_views and config.pretrain.enabled and config.pretrain.view not in chosen:
    raise ValueError(f"config.pretrain.view {config.pretrain.view} is not among config.data.train_views "
                     f"{tuple(d.train_views)}: pretraining would see untrained views")
  block_ms = 1000 * float(d.get("holdout_block_s", 0.0))
  if not block_ms >= 0:
    raise ValueError(f"config.data.holdout_block_s: expected seconds >= 0 (0: the view in time order), got "
                     f"{d.holdout_block_s}")
  timestamp = np.asarray(train_split.arrays["timestamp"][:])
  trained, selected, held_out = [], [], []
  for v in sorted(set(chosen)):
    rows = np.nonzero(view == v)[0]
    rows = rows[np.argsort(timestamp[rows], kind="stable")]
    # The units cut at the fractions: the frames in time order, or blocks of `holdout_block_s` seconds from the
    # view's first frame in an order drawn once per view (the same for every config.seed, so that seeds differ
    # in training only).
    unit = np.arange(len(rows))
    order = unit
    if block_ms and len(rows):
      unit = (timestamp[rows] - timestamp[rows[0]]) // block_ms
      order = np.unique(unit)
      order = order[np.random.default_rng([HOLDOUT_BLOCK_SEED, v]).permutation(len(order))]
    cut = int(round(d.train_fraction * len(order)))
    end = min(len(order), cut + int(round(select * len(order))))
    for out, (a, b) in zip((trained, selected, held_out), ((0, cut), (cut, end), (end, len(order)))):
      out.append(rows[np.isin(unit, order[a:b])])
  cat = lambda parts: np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
  if select and not sum(len(p) for p in selected):
    raise ValueError(f"config.data.select_fraction={select}: selects no frame of the trained views")
  if d.train_fraction + select < 1 - 1e-9 and not sum(len(p) for p in held_out):
    raise ValueError(f"config.data.train_fraction={d.train_fraction:g} with select_fraction={select:g} holds out "
                     f"no frame of the trained views" + (f" (too few blocks of data.holdout_block_s="
                                                        f"{d.holdout_block_s:g} s in a view: shorter blocks)"
                                                        if block_ms else ""))
  return cat(trained), cat(selected), cat(held_out)


def train_view_frames(config, train_split) -> tuple[np.ndarray, np.ndarray]:
  """(trained rows, held-out rows) of `train_view_parts`."""
  trained, _, held_out = train_view_parts(config, train_split)
  return trained, held_out


def selection_split(config, train_split):
  """The SubsetSplit of the selection rows (`data.select_fraction` > 0), which validation then uses in place of
  the val views; None when model selection is on the val views (the default)."""
  if not config.data.get("select_fraction", 0.0):
    return None
  return SubsetSplit(train_split, train_view_parts(config, train_split)[1])


def restrict_train_split(config, train_split):
  """The train split itself by default, else the SubsetSplit of the rows `train_view_frames` trains on."""
  if not config.data.train_views and config.data.train_fraction >= 1:
    return train_split
  return SubsetSplit(train_split, train_view_frames(config, train_split)[0])
