"""The plan of the reproduction: every run (`PLAN`), the steps per size and mode (`STEPS`), and `make_plan`,
which turns them into the runs of one invocation."""
from __future__ import annotations

import dataclasses
import json
import os
import sys
from typing import Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # the repo
SIZES = ("tiny", "cpu", "paper")


@dataclasses.dataclass(frozen=True)
class PlanRow:
  """One experiment: run `name` for each of its seeds."""
  name: str                      # run name: workdirs OUT/runs/<name>-seed<k>
  config: str                    # config file under configs/
  study: str                     # main (Table I, CDF, overhead) | dropout | pretrain | motivation | steps |
                                 # placements | identity (--studies rows)
  overrides: tuple = ()          # ((config key, value), ...) beyond the size's defaults
  seeds: str = "all"             # "all": the --seeds seeds; "one": seed 0 only; "two": the first two of them
  splits: tuple = ("test",)      # bin/evaluate splits ("heldout": the train frames the run held out)
  subsets: bool = False          # bin/evaluate also evaluates each modality subset (the dropout ablation's rows)
  steps_factor: float = 1        # train this many times the plan's steps (pretraining unchanged); --quick
                                 # leaves such rows out (at the quick steps they would repeat another row)
  opt_in: bool = False           # run only with --steps_study (a steps row) or --studies (a STUDIES row), or
                                 # when named in --variants; the report still includes its finished runs
  quick: bool = True             # --quick keeps this row (False: a row whose code another quick row covers)
  steps_scale: float = 1.0       # a slow learner's share of the plan's steps (every mode, --steps included):
                                 # the budget goes where the val curve had not flattened (docs/FINDINGS.md)
  one_placement: bool = False    # train on the plan's dataset simulated with every train view at the first
                                 # one's placement (data.sim_one_train_placement; its own root, <root>-oneplacement)
  same_view_blocks: bool = False  # the cuts of data.train_fraction / select_fraction apply to blocks of
                                  # SAME_VIEW_BLOCK_S[size] (data.holdout_block_s)


# Late fusion and CondConv + CLN were still improving on val over the last 30% of the steps, in every seed,
# when every row had the plan's steps; CondConv's best val error fell further at these steps too
# (docs/FINDINGS.md). CondConv's ablation, placement and identity rows train as long as its main row, so that
# each compares with it at equal steps.
SLOW_STEPS_SCALE = 1.5
# The same-view rows hold out blocks of this many seconds of a view, drawn at random (data.holdout_block_s):
# long against a frame (30 frames) and short against a lap of the track, so that the car's other passes trained
# the model where each held-out block shows it, and the same-view error measures a placement over the positions
# it was trained on. The end of a view, held out whole, showed a stretch of track its earlier frames rarely
# covered (docs/FINDINGS.md).
SAME_VIEW_BLOCK_S = {"tiny": 0.2, "cpu": 2.0, "paper": 2.0}  # per size (tiny views are 1.6 s long)
# The motivation rows' split of train view 0's frames: 70% trained on, 10% select the checkpoint, 20% held out.
ONE_VIEW_OVERRIDES = (("data.train_views", (0,)), ("data.train_fraction", 0.7), ("data.select_fraction", 0.1))

PLAN = (
    # Table I, the CDF and the overhead table: every variant with the paper's training recipe.
    PlanRow("early", "early", "main"),
    PlanRow("condconv", "condconv", "main", subsets=True, steps_scale=SLOW_STEPS_SCALE),
    PlanRow("cln", "cln", "main"),
    PlanRow("late", "late", "main", steps_scale=SLOW_STEPS_SCALE),
    PlanRow("both", "both", "main", steps_scale=SLOW_STEPS_SCALE),
    PlanRow("pose_token", "pose_token", "main"),
    PlanRow("cross_attention", "cross_attention", "main"),
    # Modality dropout: condconv (keep prob 0.5 in "condconv") against keep prob 1.0 (no dropout).
    PlanRow("condconv-nodropout", "condconv", "dropout", (("train.modality_keep_prob", 1.0),), seeds="one",
            subsets=True, steps_scale=SLOW_STEPS_SCALE),
    # Backbone pretraining: condconv and cln (pretrained in "condconv", "cln") from scratch.
    PlanRow("condconv-nopretrain", "condconv", "pretrain", (("pretrain.enabled", False),), seeds="one",
            steps_scale=SLOW_STEPS_SCALE),
    PlanRow("cln-nopretrain", "cln", "pretrain", (("pretrain.enabled", False),), seeds="one"),
    # Motivation: early and late fusion (as in the paper's study) trained on one viewpoint (pretraining too),
    # recorded as often as the train split has views (one_placement: GDTM's repeated trials of a view), so that
    # each has as many frames as the models trained on every placement; one recording of 25 s is memorised, not
    # learned (docs/FINDINGS.md). The frames are cut into blocks of SAME_VIEW_BLOCK_S: 70% of them are trained
    # on, 10% select the checkpoint (and weight late fusion's observers; never the unseen val views: these models
    # are judged on new views, so they must not be chosen on them), 20% are held out. Each is tested on the
    # held-out frames and on the unseen test views (the plan's own).
    *(PlanRow(f"{m}-1view", m, "motivation", ONE_VIEW_OVERRIDES, seeds="one", splits=("test", "heldout"),
              one_placement=True, same_view_blocks=True, steps_scale=scale)
      for m, scale in (("early", 1.0), ("late", SLOW_STEPS_SCALE))),
    # Calibration of the benchmark: early fusion on 80% of the SAME_VIEW_BLOCK_S blocks of every train view,
    # tested on the other 20% (the same views) and on the unseen test views. On GDTM the unseen views cost early
    # fusion about 2x its same-view error; the placement family is calibrated to that ratio (docs/FINDINGS.md).
    # Every seed: one seed's same-view error is too noisy a denominator.
    PlanRow("early-sameview", "early", "calibration", (("data.train_fraction", 0.8),), splits=("test", "heldout"),
            same_view_blocks=True),
    # Training length: early fusion and CLN at 3x the steps. At the plan's steps CLN had not separated from
    # early fusion; is it undertrained (CLN's pose pathway, two scalars per norm, learns slowly)?
    # Opt-in (--steps_study).
    PlanRow("early-3x", "early", "steps", seeds="one", steps_factor=3, opt_in=True),
    PlanRow("cln-3x", "cln", "steps", seeds="one", steps_factor=3, opt_in=True),
)
PLACEMENT_VIEWS = (1, 3, 6)
# Beyond the paper (--studies), the rows they train: placements needed. Early fusion and CondConv trained on
# the first k train views (k in PLACEMENT_VIEWS; all of them is the main rows), 2 seeds, model selection on the
# val views as in the main rows. A size's rows with k >= its train views are left out (tiny has 4).
STUDY_ROWS = tuple(PlanRow(f"{m}-views{k}", m, "placements", (("data.train_views", tuple(range(k))),), seeds="two",
                           opt_in=True, quick=k == 1, steps_scale=SLOW_STEPS_SCALE if m == "condconv" else 1.0)
                   for m in ("early", "condconv") for k in PLACEMENT_VIEWS) + (
    # Pose as geometry or as node identity: CondConv given each node's one-hot index in place of its pose
    # (model.pose_input), every seed, against the main condconv and early rows. Early fusion pools the tokens of
    # all nodes alike; a conditioned model also learns which node a sensor belongs to.
    PlanRow("condconv-nodeid", "condconv", "identity", (("model.pose_input", "node_id"),), opt_in=True,
            steps_scale=SLOW_STEPS_SCALE),)
# The --studies: their rows (STUDY_ROWS, studies "placements" and "identity") and the extra bin/evaluate passes
# of the main rows' runs (`study_evals`); "interpolation" reads the main rows' test predictions and needs neither.
STUDIES = ("pose_noise", "node_drop", "placements", "identity", "interpolation")
POSE_NOISE_CM = (1, 5, 10, 25)     # test-time position noise, std per axis (cm)
POSE_NOISE_DEG = (1, 2, 5, 10)     # test-time rotation noise, std per axis of the rotation vector (degrees)
POSE_NOISE_MODELS = ("condconv", "cln", "both", "late")  # the models given poses (late: its known transform)
NODE_DROP_MODELS = ("early", "condconv", "cln", "late", "both")
STUDY_SEEDS = 1                    # the study evaluations of a main row: its first seed (the budget)


@dataclasses.dataclass(frozen=True)
class StudyEval:
  """One extra bin/evaluate pass of a finished main-row run (test split, all modalities, no summary):
  folder eval-<name>; `kind` position | rotation (pose noise, `level` its std in cm / degrees) | node (a node
  missing, `level` the node index)."""
  study: str
  kind: str
  level: float

  @property
  def name(self) -> str:
    from flexloc_jax.eval.evaluate import eval_modes  # the same folder names bin/evaluate gives by default
    modes = {"position": eval_modes(pose_noise_cm=self.level), "rotation": eval_modes(pose_noise_deg=self.level),
             "node": eval_modes(drop_node=int(self.level))}[self.kind]
    return "-".join(["test"] + modes)

  def flags(self) -> list:
    return {"position": [f"--pose_noise_cm={self.level:g}"], "rotation": [f"--pose_noise_deg={self.level:g}"],
            "node": [f"--drop_node={int(self.level)}"]}[self.kind]


def study_evals(row_name: str, seed: int, quick: bool, num_nodes: int = 3) -> tuple:
  """The study evaluations of a main row's run: pose noise for POSE_NOISE_MODELS, each node dropped for
  NODE_DROP_MODELS, on the first STUDY_SEEDS seeds. --quick: one level of each noise and node 0 (the code,
  not the curve)."""
  if seed >= STUDY_SEEDS:
    return ()
  cms, degs, nodes = ((5,), (5,), (0,)) if quick else (POSE_NOISE_CM, POSE_NOISE_DEG, tuple(range(num_nodes)))
  out = []
  if row_name in POSE_NOISE_MODELS:
    out += [StudyEval("pose_noise", "position", float(c)) for c in cms]
    out += [StudyEval("pose_noise", "rotation", float(d)) for d in degs]
  if row_name in NODE_DROP_MODELS:
    out += [StudyEval("node_drop", "node", float(k)) for k in nodes]
  return tuple(out)


# The report's name of each main variant.
LABELS = {
    "condconv": "FlexLoc (CondConv)", "cln": "FlexLoc-light (CLN)", "both": "CondConv + CLN",
    "early": "Early fusion (no pose)", "late": "Late fusion (pose transform + Kalman)",
    "pose_token": "Pose token", "cross_attention": "Cross-attention pose fusion",
}

# (train.num_steps, pretrain.steps per backbone) per size and mode. cpu full: the config's cpu defaults (so that
# the quick start's bin/train is the plan's run), the 25 runs within 90 minutes on 2 cores (--jobs=2;
# docs/FINDINGS.md). quick: a smoke run of the whole plan within 15 minutes (too short for the models to learn).
STEPS = {
    "tiny": {"full": (20, 4), "quick": (4, 2)},
    "cpu": {"full": (700, 200), "quick": (60, 20)},
    "paper": {"full": (100_000, 3000), "quick": (2000, 100)},
}
FULL_SEEDS = 3
# The config's data.sim_placement and the simulator's DEFAULT_PLACEMENT (imported by this module only lazily,
# as it pulls in the simulator); runs on another placement name it in their overrides.
DEFAULT_PLACEMENT = "sectors"
VALIDATIONS = 10  # validations per run (model selection on the val views)


@dataclasses.dataclass
class Run:
  row: PlanRow
  seed: int
  workdir: str
  size: str
  steps: int
  pretrain_steps: int
  data_root: Optional[str] = None
  studies: tuple = ()            # StudyEval passes beyond row.splits (--studies, main rows)
  placement: str = DEFAULT_PLACEMENT  # the simulated dataset's node placement (data.sim_placement)
  one_placement_sim: dict = dataclasses.field(default_factory=dict)  # a given data root's simulator preset and
                                 # seed, for its one-placement variant (`one_placement_settings`)

  @property
  def name(self) -> str:
    return f"{self.row.name}-seed{self.seed}"

  def overrides(self) -> dict:
    """Config overrides (key -> value) of this run, train.num_steps included."""
    out = {"seed": self.seed, "train.num_steps": self.steps, "pretrain.steps": self.pretrain_steps}
    if self.data_root:
      out["data.root"] = self.data_root
    if self.placement != DEFAULT_PLACEMENT:
      out["data.sim_placement"] = self.placement
    if self.row.same_view_blocks:
      out["data.holdout_block_s"] = SAME_VIEW_BLOCK_S[self.size]
    if self.row.one_placement:  # relative to the repository, as the config's data.root, when none is given
      out["data.root"] = f"{self.data_root or f'data/synthetic-{self.size}'}-oneplacement"
      out["data.sim_one_train_placement"] = True
      out.update(self.one_placement_sim)
    # Every run of the reproduction shares one pretraining cache (files keyed by what they depend on, so the
    # variants of one seed pretrain each backbone once; train.pretrain_backbones).
    out["pretrain.cache_dir"] = os.path.join(os.path.dirname(os.path.dirname(self.workdir)), "pretrain-cache")
    # Validation VALIDATIONS times a run, the best checkpoint selected (on the val views, unless
    # data.select_fraction names frames of the trained views).
    out["train.eval_every"] = max(1, self.steps // VALIDATIONS)
    out.update(dict(self.row.overrides))
    return out

  def train_command(self) -> list:
    args = [sys.executable, os.path.join(ROOT, "bin", "train"),
            f"--config={os.path.join(ROOT, 'configs', self.row.config + '.py')}:{self.size}",
            f"--workdir={self.workdir}", "--noevaluate"]  # each split's evaluation is its own eval_command
    return args + [f"--config.{k}={_flag_value(v)}" for k, v in self.overrides().items()]

  def eval_dir(self, split: str) -> str:
    """eval-<split> of a split of row.splits, eval-<name> of a study evaluation."""
    return os.path.join(self.workdir, f"eval-{split}")

  def eval_names(self) -> list:
    """Every evaluation of the run: its row's splits, then its study evaluations' names."""
    return list(self.row.splits) + [e.name for e in self.studies]

  def eval_command(self, split: str) -> list:
    """bin/evaluate of a split of row.splits, or of a study evaluation named `split`."""
    base = [sys.executable, os.path.join(ROOT, "bin", "evaluate"), f"--workdir={self.workdir}",
            f"--out={self.eval_dir(split)}"]
    study = next((e for e in self.studies if e.name == split), None)
    if study is not None:
      return base + ["--split=test", "--nosubsets", "--nosummary"] + study.flags()
    return (base + [f"--split={split}"]
            + ([] if self.row.subsets else ["--nosubsets"]) + ([] if self.has_summary(split) else ["--nosummary"]))

  def has_summary(self, split: str) -> bool:
    """Params and MACs depend on the variant's config alone: the overhead table needs them once per main row,
    from its first seed's test evaluation (the others skip its two compilations)."""
    return split == "test" and self.row.study == "main" and self.seed == 0


def _flag_value(v) -> str:
  return v if isinstance(v, str) else repr(v)


def make_plan(out: str, size: str, seeds: int, quick: bool, steps: Optional[int] = None,
              pretrain_steps: Optional[int] = None, variants: Sequence[str] = (),
              data_root: Optional[str] = None, steps_study: bool = False, studies: bool = False,
              placement: str = DEFAULT_PLACEMENT) -> list:
  """The runs of `PLAN` (restricted to the row names in `variants`, when given) for `seeds` seeds. Opt-in
  rows are included when `variants` names them, the training-length rows also with `steps_study`, the
  STUDIES rows with `studies`, which also gives the main rows' runs their `study_evals`."""
  if size not in SIZES:
    raise ValueError(f"--size={size}: expected one of {', '.join(SIZES)}")
  if seeds < 1:
    raise ValueError(f"--seeds={seeds}: expected >= 1")
  names = [r.name for r in PLAN + STUDY_ROWS]
  unknown = [v for v in variants if v not in names]
  if unknown:
    raise ValueError(f"--variants: unknown {', '.join(unknown)}; the plan has {', '.join(names)}")
  default_steps, default_pre = STEPS[size]["quick" if quick else "full"]
  steps = default_steps if steps is None else steps
  pretrain_steps = default_pre if pretrain_steps is None else pretrain_steps
  if steps < 1 or pretrain_steps < 1:
    raise ValueError(f"--steps={steps} / --pretrain_steps={pretrain_steps}: expected >= 1")
  train_views = _train_views(size)
  one_sim = one_placement_settings(data_root)
  runs = []
  for row in PLAN + STUDY_ROWS:
    if (variants and row.name not in variants) or (quick and (row.steps_factor != 1 or not row.quick)):
      continue
    if row.one_placement and one_sim is None:
      continue  # real recordings: no one-placement variant (the report's claim reads 'missing')
    wanted = (steps_study and row.study == "steps") or (studies and row.study in STUDIES)
    if row.opt_in and not wanted and row.name not in variants:
      continue
    views = dict(row.overrides).get("data.train_views")
    if row.study == "placements" and views is not None and len(views) >= train_views:
      continue  # all of this size's train views: the main row
    row_seeds = {"all": range(seeds), "one": (0,), "two": range(min(2, seeds))}[row.seeds]
    for seed in row_seeds:
      extra = study_evals(row.name, seed, quick) if studies and row.study == "main" else ()
      runs.append(Run(row, seed, os.path.join(out, "runs", f"{row.name}-seed{seed}"), size,
                      max(1, round(steps * row.steps_factor * row.steps_scale)), pretrain_steps, data_root, extra,
                      placement, one_sim if row.one_placement else {}))
  # Seed-major: every experiment's first seed runs before any second seed, so an interrupted reproduction
  # already has one seed of everything (its report says which runs are missing). Within a seed the longest
  # runs start first, so that at --jobs=N the last runs to finish are short ones.
  return sorted(runs, key=lambda r: (r.seed, -r.steps))



def dataset_root(size: str, placement: str, data_root: Optional[str] = None) -> Optional[str]:
  """The runs' dataset root: `data_root` (absolute), else for a placement other than the default its own
  data/synthetic-<size>-<placement> (a root holds one placement), else None (the config's data.root)."""
  from flexloc_jax.sim.simulate import PLACEMENTS
  if placement not in PLACEMENTS:
    raise ValueError(f"--placement={placement}: expected one of {', '.join(PLACEMENTS)}")
  if not data_root and placement != DEFAULT_PLACEMENT:
    data_root = os.path.join(ROOT, "data", f"synthetic-{size}-{placement}")
  return os.path.abspath(data_root) if data_root else None


def one_placement_settings(data_root: Optional[str]) -> Optional[dict]:
  """The simulator settings that make `data_root`'s one-placement variant share its val and test views:
  {} for the config's default dataset (None) and for a root not yet simulated (the runner simulates it with
  the defaults), {data.sim_preset, data.sim_seed} from a simulated root's views.json, None for a root without
  one (real recordings: no simulated variant can share their views)."""
  path = os.path.join(data_root or "", "views.json")
  if not data_root or not os.path.exists(data_root):
    return {}
  try:
    with open(path) as fh:
      doc = json.load(fh)
    return {"data.sim_preset": str(doc["preset"]), "data.sim_seed": int(doc["seed"])}
  except (OSError, ValueError, KeyError, TypeError):
    return None


def _train_views(size: str) -> int:
  """Train views of the size's default synthetic dataset (the simulator's preset)."""
  from flexloc_jax.sim.simulate import PRESETS
  return int(PRESETS[size].views["train"])
