"""The experiment config: one TOML file, one section per module, every key checked.

Sections and the dataclass that owns each::

    seed = 0                 # the experiment seed every random stream derives from
    [grid]                   # alwork.data.bev.BevGrid
    [sim.highway]            # alwork.sim.HighwayConfig
    [sim.urban]              # alwork.sim.UrbanConfig
    [sim.lidar]              # alwork.sim.LidarConfig
    [sim.drives]             # alwork.sim.DriveConfig (drive pools: interval, scenario shares)
    [labels]                 # alwork.data.samples.LabelRules
    [model]                  # alwork.model.ModelConfig
    [train]                  # alwork.model.train.TrainConfig
    [scoring]                # alwork.uncertainty.frame_scores.ScoringConfig (MC samples, frame aggregation)
    [uncertainty]            # alwork.uncertainty.estimators.UncertaintyConfig (estimator, MC design, fusion)
    [data]                   # DataSettings: which frames form the labeled set, pool, tests
    [al]                     # ALSettings: strategy, budget per round, training per round
    [runtime]                # RuntimeSettings: device and autocast (where it runs, not what)
    [backend]                # BackendSettings: which detector trains, scores, evaluates
    [cost]                   # alwork.acquire.cost.CostSettings: seconds of annotation per frame and box

A missing section keeps its defaults; an unknown section or key is refused by name, and
so is a value out of its range (each section's dataclass checks its own). Everything is
checked when the file is read, before any command simulates, trains or writes: an error
reads ``configs/x.toml: train.steps: must be >= 1, got -5``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from alwork.data.bev import BevGrid
from alwork.config.load import check_int64, check_range, from_dict, load_toml
from alwork.acquire.cost import CostSettings
from alwork.errors import AlworkError, ConfigError
from alwork.uncertainty.estimators import UncertaintyConfig
from alwork.model import ModelConfig, check_grid
from alwork.data.samples import LabelRules
from alwork.uncertainty.frame_scores import ScoringConfig
from alwork.sim import DriveConfig, HighwayConfig, LidarConfig, UrbanConfig
from alwork.acquire.budget import Budget
from alwork.model.train import TrainConfig, with_legacy_values

if TYPE_CHECKING:
    from alwork.pool.plan import RoundPlan


@dataclass
class SimSettings:
    """Simulator: the two domains, the sensor, and drives (used when ``data.pool_drives``
    > 0; ``data.frames_per_drive`` sets their length)."""

    highway: HighwayConfig = field(default_factory=HighwayConfig)
    urban: UrbanConfig = field(default_factory=UrbanConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    drives: DriveConfig = field(default_factory=DriveConfig)

    def domain(self, name: str) -> HighwayConfig | UrbanConfig:
        from alwork.sim import domain_config

        domain_config(name, {})  # an unknown domain fails here, naming the known ones
        return getattr(self, name)


@dataclass(frozen=True)
class DataSettings:
    """Where an experiment's frames come from.

    ``source = "sim"``: simulated into ``root/<experiment>/<split>`` with seeds derived
    from the experiment seed: a highway initial labeled set (the detector "trained on
    highway scenes"), an urban pool (optionally mixed with highway frames), and highway and
    urban test sets. ``source = "kitti"``: the named KITTI-layout folders instead (any may
    be omitted except ``labeled`` and ``pool``).

    Drives (``pool_drives`` > 0, simulated only): the urban pool is ``pool_drives`` drives
    of ``frames_per_drive`` frames each (``pool_urban`` is then not read), scenario types
    and frame interval from ``[sim.drives]``; the urban test set is
    ``ceil(test_urban / frames_per_drive)`` further drives of the same length (so it may
    hold up to ``frames_per_drive - 1`` frames more than ``test_urban``), other drives
    of the same worlds' stream than the pool's. ``pool_drives = 0``: i.i.d. frames.

    ``kitti_drive_ids`` (``source = "kitti"``): a CSV with columns ``frame_key`` (the
    database key, ``<split>/<frame id>``) or ``frame_id`` (the KITTI frame id, in
    whichever split holds it), and ``drive_id`` (the sequence), applied when the frames
    are added; a frame it does not name has no drive.
    """

    source: Literal["sim", "kitti"] = "sim"
    root: str = "data/experiments"
    labeled_highway: int = 60
    pool_urban: int = 200
    pool_highway: int = 0
    test_highway: int = 40
    test_urban: int = 40
    kitti_labeled: str = ""
    kitti_pool: str = ""
    kitti_tests: dict[str, str] = field(default_factory=dict)
    pool_drives: int = 0
    frames_per_drive: int = 20
    kitti_drive_ids: str = ""

    def __post_init__(self) -> None:
        if not self.root:
            raise ConfigError("data.root: must name a folder, got ''")
        for name in ("labeled_highway", "pool_urban", "pool_highway", "test_highway", "test_urban",
                     "pool_drives"):
            check_range("data", self, name, 0)
        check_range("data", self, "frames_per_drive", 1)
        if self.source == "sim":
            # Round 0 trains on the labeled set and every later round draws from the pool.
            check_range("data", self, "labeled_highway", 1)
            if self.kitti_drive_ids:
                raise ConfigError("data.kitti_drive_ids: only for source = 'kitti' (simulated "
                                  "frames carry their drives)")
            if self.urban_pool_frames() + self.pool_highway < 1:
                raise ConfigError(
                    "data.pool_urban: the pool is empty (pool_urban + pool_highway = 0); "
                    "give it at least one frame"
                )
        else:
            for name in ("kitti_labeled", "kitti_pool"):
                if not getattr(self, name):
                    raise ConfigError(f"data.{name}: source = 'kitti' needs this folder")
        for split, folder in self.kitti_tests.items():
            if not split or not folder:
                raise ConfigError(f"data.kitti_tests: needs a name and a folder per split, got {split!r} = {folder!r}")

    def urban_pool_frames(self) -> int:
        """Frames of the urban pool: ``pool_drives * frames_per_drive`` for drives, else
        ``pool_urban``."""
        return self.pool_drives * self.frames_per_drive if self.pool_drives else self.pool_urban

    def test_urban_drives(self) -> int:
        """Drives of the urban test set (0 for an i.i.d. one)."""
        return math.ceil(self.test_urban / self.frames_per_drive) if self.pool_drives else 0


@dataclass(frozen=True)
class ALSettings:
    """One acquisition round: strategy, budget (frames, boxes or hours), and how it retrains.

    Training per round (``epochs`` > 0): start from the weights ``init`` names, then take

        steps = max(min_steps, ceil(epochs * n_acquired / k)),  k = target frames per batch,

    where ``n_acquired`` counts the frames acquired from the pool so far and each batch of
    ``train.batch_size`` holds ``k = max(1, round(batch_size * target_share))`` of them
    (all of it when the initial labeled set is empty); the initial labeled set fills the
    rest. So every acquired frame is seen ``epochs`` times, however many there are, and
    the highway frames cannot dilute them. ``epochs = 0`` is the fixed-steps rule (the
    one stored experiments without ``epochs`` trained by): ``finetune_steps`` steps drawn
    uniformly from the whole labeled set, starting from the previous round (``finetune``)
    or from scratch.
    """

    strategy: str = "mi"
    batch_frames: int = 20
    batch_boxes: int = 0  # > 0: budget in labeled boxes instead of frames
    batch_hours: float = 0.0  # > 0: budget in hours of annotation, priced by [cost]
    # Read by nothing (a study's [study] rounds and `alwork run --rounds` decide), but kept:
    # the configs stored in existing databases carry it, and reading is strict.
    rounds: int = 4
    init: Literal["round0", "previous", "scratch"] = "round0"
    epochs: float = 8.0  # the pilot in the README chose it (random only, before any comparison)
    target_share: float = 0.5
    min_steps: int = 50
    finetune_lr: float = 5e-4  # for init 'round0' / 'previous'; 'scratch' uses train.lr
    finetune: bool = True  # epochs = 0 only: fine-tune from the last round, else from scratch
    finetune_steps: int = 300  # epochs = 0 only
    label_source: Literal["oracle", "people"] = "oracle"
    strategy_options: dict[str, Any] = field(default_factory=dict)
    # > 0: each round scores a seeded random subset of this many unlabeled frames and
    # selects among them (alwork.acquire.candidates); 0: every unlabeled frame.
    candidates: int = 0

    def __post_init__(self) -> None:
        # The strategy's name and options are checked by check_strategy when a config
        # file is read, not here: a study stores its full-pool reference under the name
        # "full", which labels the whole pool and is no selection rule.
        if not self.strategy:
            raise ConfigError("al.strategy: must name a strategy, got ''")
        check_range("al", self, "batch_frames", 1)
        check_range("al", self, "batch_boxes", 0)
        check_range("al", self, "batch_hours", 0)
        if self.batch_boxes > 0 and self.batch_hours > 0:
            raise ConfigError("al.batch_hours: give a budget in boxes (batch_boxes) or in hours, not both")
        check_range("al", self, "rounds", 1)
        check_range("al", self, "epochs", 0)
        check_range("al", self, "target_share", 0, 1, lo_open=True)
        check_range("al", self, "min_steps", 1)
        check_range("al", self, "finetune_steps", 1)
        check_range("al", self, "finetune_lr", 0, lo_open=True)
        check_range("al", self, "candidates", 0)
        if 0 < self.candidates < self.batch_frames and self.batch_boxes == 0:
            raise ConfigError(f"al.candidates: {self.candidates} candidates cannot fill a batch of "
                              f"{self.batch_frames} frames (0: every pool frame)")
        if self.candidates and self.strategy_options.get("candidates", self.candidates) != self.candidates:
            raise ConfigError("al.candidates: set it there or in al.strategy_options, not both")
        if self.epochs > 0 and not self.finetune:
            raise ConfigError(
                "al.finetune: false is the fixed-steps rule's spelling of init = 'scratch' and only "
                "applies with epochs = 0; set al.init instead"
            )

    def budget(self, cost: CostSettings | None = None) -> Budget:
        """The round budget: ``batch_hours`` hours priced by ``cost`` (the ``[cost]``
        section) when set (> 0), else ``batch_boxes`` boxes when set, else
        ``batch_frames``."""
        if self.batch_hours > 0:
            return (cost or CostSettings()).budget(self.batch_hours)
        if self.batch_boxes > 0:
            return Budget("boxes", self.batch_boxes)
        return Budget("frames", self.batch_frames)

    def round_options(self) -> dict[str, Any]:
        """The strategy options a round stores: ``strategy_options``, with ``candidates``
        when it is set (> 0), so that a resumed round scores the same subset."""
        options = dict(self.strategy_options)
        if self.candidates:
            options["candidates"] = self.candidates
        return options

    def round_plan(self, cost: CostSettings | None = None) -> RoundPlan:
        """The plan of this section's rounds: strategy (by name; checked when the config
        was read, looked up by :func:`alwork.pool.plan.resolve_plan`), budget priced by
        ``cost``, label source, init and options."""
        from alwork.pool.plan import RoundPlan

        return RoundPlan(strategy=self.strategy, budget=self.budget(cost), label_source=self.label_source,
                         init=self.round_init(), strategy_options=self.round_options())

    def round_init(self) -> str:
        """Where a round's training starts (a value of ``pool.schema.INIT_POLICIES``)."""
        if self.epochs > 0:
            return self.init
        return "previous" if self.finetune else "scratch"

    def target_per_batch(self, batch_size: int, n_initial: int) -> int:
        """Acquired frames in each training batch of ``batch_size`` (the rule above)."""
        if n_initial == 0:
            return batch_size
        return min(batch_size, max(1, round(batch_size * self.target_share)))

    def round_steps(self, n_acquired: int, n_initial: int, batch_size: int) -> int:
        """Optimiser steps of a round whose labeled set holds ``n_initial`` initial and
        ``n_acquired`` acquired frames (the rule above)."""
        if self.epochs == 0:
            return self.finetune_steps
        k = self.target_per_batch(batch_size, n_initial)
        return max(self.min_steps, math.ceil(self.epochs * n_acquired / k))


@dataclass(frozen=True)
class RuntimeSettings:
    """Where an experiment runs (the ``[runtime]`` section): not part of what it computes.

    ``device``: ``"auto"`` takes a GPU when ``torch.cuda.is_available()``, else the CPU;
    ``"cpu"`` / ``"cuda"`` insist (``cuda`` without one is a one-line error before
    anything runs). ``CUDA_VISIBLE_DEVICES`` picks among several GPUs. The command-line
    ``--device`` overrides it.

    ``autocast``: ``"bf16"`` runs the training forward under ``torch.autocast`` in
    bfloat16 on CUDA (convolutions and matmuls; the box geometry stays float32); on the
    CPU it is ignored, so CPU training stays float32 and bit-identical to ``"none"``
    (bf16 autocast on a CPU is slower there, not faster). Evaluation and MC scoring
    always run in float32.

    Neither value enters a checkpoint's config or its hash (:func:`alwork.model.train.resolved_config`)
    nor the round-0 sharing key of a study: a checkpoint trained on a GPU resumes and
    loads on the CPU and the other way round. Results agree across devices only to float
    rounding (GPU kernels sum in other orders), bf16 to bf16 rounding, so each checkpoint
    records the device and autocast it was trained with (``payload["runtime"]``).
    """

    device: Literal["auto", "cpu", "cuda"] = "auto"
    autocast: Literal["none", "bf16"] = "none"

    def __post_init__(self) -> None:
        # from_dict checks the Literals of a file; this catches values given in code.
        for name, choices in (("device", ("auto", "cpu", "cuda")), ("autocast", ("none", "bf16"))):
            if getattr(self, name) not in choices:
                raise ConfigError(f"runtime.{name}: must be one of {', '.join(map(repr, choices))}, "
                                  f"got {getattr(self, name)!r}")

    def torch_device(self, where: str = "runtime.device"):
        """The ``torch.device`` to run on; ``where`` names the setting in the error."""
        import torch

        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ConfigError(
                f"{where}: 'cuda' asked for, but torch {torch.__version__} sees no usable GPU here "
                f"({'a CPU-only build' if torch.version.cuda is None else 'no CUDA device visible'}); "
                "use 'cpu' or 'auto'"
            )
        return torch.device(self.device)

    def autocast_dtype(self, device):
        """The autocast dtype training uses on ``device``: bfloat16 for ``"bf16"`` on CUDA,
        else None (float32)."""
        import torch

        return torch.bfloat16 if self.autocast == "bf16" and device.type == "cuda" else None


@dataclass(frozen=True)
class BackendSettings:
    """Which backend trains, scores and evaluates (the ``[backend]`` section).

    ``factory``: ``"detector"`` (alwork's MC-dropout detector), another name registered
    in the entry point group ``alwork.backends`` (``"external"`` ships with alwork), or
    ``"package.module:callable"``. The callable gets an :class:`alwork.api.BackendContext`
    and returns an object with ``score``, ``train`` and ``evaluate`` (docs/backends.md).
    ``options``: handed to it as ``context.options``, as written.
    """

    factory: str = "detector"
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.factory.strip():
            raise ConfigError("backend.factory: must name a backend, got ''")


@dataclass
class Settings:
    """A complete experiment config (see module docstring)."""

    seed: int = 0
    grid: BevGrid = field(default_factory=BevGrid)
    sim: SimSettings = field(default_factory=SimSettings)
    labels: LabelRules = field(default_factory=LabelRules)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    data: DataSettings = field(default_factory=DataSettings)
    al: ALSettings = field(default_factory=ALSettings)
    runtime: RuntimeSettings = field(default_factory=RuntimeSettings)
    backend: BackendSettings = field(default_factory=BackendSettings)
    cost: CostSettings = field(default_factory=CostSettings)

    def __post_init__(self) -> None:
        # Sections that must agree: a grid the backbone cannot tile would otherwise only
        # fail when the first detector is built, after the data are simulated.
        check_int64("seed", self.seed)
        check_grid(self.model, self.grid)
        fpd = self.sim.drives.frames_per_drive
        if self.data.pool_drives and fpd not in (DriveConfig().frames_per_drive, self.data.frames_per_drive):
            # Two places for one number: refuse the one experiments do not read rather
            # than ignore it.
            raise ConfigError(f"sim.drives.frames_per_drive: experiments take it from "
                              f"data.frames_per_drive ({self.data.frames_per_drive}), got {fpd}")

    def drive_config(self) -> DriveConfig:
        """``[sim.drives]`` with ``data.frames_per_drive``: what a drive split is built with."""
        return replace(self.sim.drives, frames_per_drive=self.data.frames_per_drive)


def check_strategy(al: ALSettings) -> None:
    """Refuse an unknown ``al.strategy`` or an option it does not take (ConfigError)."""
    from alwork.acquire.strategies import check_options, get_strategy

    try:
        strategy = get_strategy(al.strategy)
    except AlworkError as exc:
        raise ConfigError(f"al.strategy: {exc}") from None
    try:
        check_options(strategy, al.strategy_options)
    except ConfigError as exc:
        raise ConfigError(f"al.strategy_options: {exc}") from None


def settings_from_dict(data: dict[str, Any], where: str = "config") -> Settings:
    """Build :class:`Settings`, refusing unknown keys and out-of-range values.

    ``where`` names the source (a file, ``"experiment e1"``); messages read
    ``where: section.key: why``.
    """
    return from_dict(Settings, data, f"{where}: ")


def stored_settings(config: dict[str, Any], where: str) -> Settings:
    """The settings an experiment stored in the database. A stored config without
    ``[al] epochs`` trained each round by the fixed-steps rule, ``epochs = 0`` (see
    :class:`ALSettings`), and one without the fast-path settings takes
    :data:`alwork.model.train.LEGACY_VALUES`, so its rounds resume as they were started."""
    config = with_legacy_values(config)
    al = config.get("al")
    if isinstance(al, dict) and "epochs" not in al:
        config = {**config, "al": {**al, "epochs": 0}}
    return settings_from_dict(config, where)


def load_settings(path: str | Path | None) -> Settings:
    """Read and check a config file (``None``: all defaults), strategy included."""
    if path is None:
        return Settings()
    data = load_toml(path)
    data.pop("tracking", None)  # where rounds are mirrored (alwork.study.tracking), not what they compute
    settings = settings_from_dict(data, str(path))
    try:
        check_strategy(settings.al)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return settings
