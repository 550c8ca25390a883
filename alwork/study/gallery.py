"""What the first acquisition round picked, seen from above: a BEV gallery per strategy.

For one seed of a study, the top frames each strategy chose in round 1 (by default the
4 best-ranked picks of ``random``, ``mi`` and ``mi_cap2``), each drawn as a bird's-eye
view: the LiDAR points as an occupancy image, the ground-truth vehicles outlined, and
the detections of the model the round selected with (round 0's checkpoint) coloured by
their mutual information. Each panel's caption gives the frame, the score the selection
stored for it, its rank, scenario and drive.

The detections are recomputed, not stored: the same MC-dropout call as the round's
scoring (:meth:`alwork.backends.detector.DetectorBackend.score`: ``scoring.mc_samples`` passes,
masks seeded by ``(experiment seed, "mc", frame id)``, detections down to
``scoring.prob_floor``), so a panel shows exactly the detections the frame score was
aggregated from.

Entry point: :func:`write_gallery`. The pieces (:func:`round_picks`, a database read;
:func:`top_picks` and :func:`draw_frame`, pure) are public for tests and other figures.
Figures are bare ``Figure`` objects on an Agg canvas, never pyplot (as in
:mod:`alwork.study.figures`).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Colormap, ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from sqlalchemy import select
from sqlalchemy.orm import Session

from alwork.data.bev import BevGrid
from alwork.errors import AlworkError
from alwork.markdown import markdown_table
from alwork.pool.schema import Frame, FrameScore, Query, Round, unpack_frame_scores
from alwork.pool.store import verify_checkpoint
from alwork.study.figures import save_png
from alwork.study.roles import FULL
from alwork.study.tables import study_experiments

DEFAULT_STRATEGIES = ("random", "mi", "mi_cap2")
TABLE_COLUMNS = ["strategy", "rank", "frame_key", "score", "scenario", "drive_id", "n_gt", "n_det", "mean_mi"]
PICK_COLUMNS = ["strategy", "experiment", "round", "rank", "frame_key", "path", "score", "scenario", "drive_id",
                "checkpoint_path", "checkpoint_sha256"]
GT_COLOR = "tab:green"
# plasma without its palest tenth: its top end is nearly invisible on a white background.
MI_CMAP: Colormap = ListedColormap(colormaps["plasma"](np.linspace(0.0, 0.88, 256)), name="mi_plasma")


@dataclass(frozen=True)
class Panel:
    """One frame of the gallery. Boxes are ``[K, 7]`` ``[x, y, z, l, w, h, yaw]`` in
    metres, LiDAR frame (docs/conventions.md section 1).

    ``points [P, 4]`` the scan (x, y, z m; reflectance); ``gt_boxes [G, 7]`` the vehicles
    (DontCare and other classes left out) with ``gt_ignored [G]`` (too few points or
    outside the grid: neither a target nor a scored ground truth); ``det_boxes [D, 7]``,
    ``det_p [D]`` (mean MC probability) and ``det_mi [D]`` (nats) the fused MC detections
    at or above the scoring floor. ``score`` is the score the selection stored (NaN
    where it stored none).
    """

    strategy: str
    rank: int
    frame_key: str
    score: float
    scenario: str | None
    drive_id: str | None
    grid: BevGrid
    points: np.ndarray
    gt_boxes: np.ndarray
    gt_ignored: np.ndarray
    det_boxes: np.ndarray
    det_p: np.ndarray
    det_mi: np.ndarray

    @property
    def n_gt(self) -> int:
        """Ground-truth vehicles that count (not ignored)."""
        return int((~self.gt_ignored).sum())

    @property
    def mean_mi(self) -> float:
        """Mean MI over the detections, nats; NaN without any."""
        return float(self.det_mi.mean()) if len(self.det_mi) else math.nan


@dataclass(frozen=True)
class GalleryResult:
    """What :func:`write_gallery` wrote: ``paths`` strategy -> PNG (strategies drawn, in
    the order asked), ``table`` one row per panel (:data:`TABLE_COLUMNS`), ``notes`` one
    line per strategy left out and why."""

    seed: int
    round_index: int
    paths: dict[str, Path]
    table: pd.DataFrame
    notes: list[str] = field(default_factory=list)

    def markdown_lines(self, relative_to: Path) -> list[str]:
        """The gallery as report lines: each figure (linked relative to ``relative_to``,
        the report's folder), the table, then the notes."""
        lines = []
        for strategy, path in self.paths.items():
            rel = path.relative_to(relative_to) if path.is_relative_to(relative_to) else path
            caption = f"Round {self.round_index} picks of {strategy} (seed {self.seed})"
            lines += [f"![{caption}]({rel.as_posix()})", "", f"*{caption}.*", ""]
        if len(self.table):
            lines += [markdown_table(self.table), ""]
        lines += [f"- {n}" for n in self.notes] + ([""] if self.notes else [])
        return lines


# -- database ---------------------------------------------------------------------------


def round_picks(
    s: Session,
    study: str,
    seed: int | None = None,
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
    round_index: int = 1,
) -> tuple[pd.DataFrame, list[str], int]:
    """Every frame round ``round_index`` selected, for each of ``strategies`` at ``seed``.

    Returns ``(picks, notes, seed)``: ``picks`` has :data:`PICK_COLUMNS`, rows by strategy
    (in the order asked) then rank (1 = chosen first); ``score`` is the frame score the round
    ranked by, read from the round's ``frame_scores`` blobs (the query's own score where
    there is none: a heuristic's SQL top-k, whose query score is that heuristic's value);
    ``checkpoint_*`` the checkpoint of round ``round_index - 1``, the model that scored
    the pool. ``seed`` None takes the study's lowest seed. A strategy the study lacks, or
    whose round has not selected yet, is left out with a note.

    Raises:
        AlworkError: no such study or seed; the study (at that seed) has none of
            ``strategies``; none of them has selected in that round yet.
    """
    if round_index < 1:
        raise AlworkError(f"gallery: round must be >= 1 (round 0 selects nothing), got {round_index}")
    exps = study_experiments(s, study)
    exps = exps[exps["strategy"] != FULL]
    seeds = sorted(int(x) for x in exps["seed"].unique())
    if seed is None and seeds:
        seed = seeds[0]
    if seed not in seeds:
        raise AlworkError(f"study {study!r} has no seed {seed} (seeds: {', '.join(map(str, seeds)) or 'none'})")
    exps = exps[exps["seed"] == seed]
    by_strategy = dict(zip(exps["strategy"], zip(exps["experiment_id"], exps["experiment"])))
    wanted = list(dict.fromkeys(strategies))
    asked = [name for name in wanted if name in by_strategy]
    if not asked:
        raise AlworkError(f"study {study!r}, seed {seed}, has none of the strategies {', '.join(wanted) or '(none)'} "
                          f"(it has {', '.join(sorted(by_strategy))})")
    notes = [f"strategy {name!r} is not in study {study!r} (seed {seed}): not drawn" for name in wanted if name not in asked]
    ids = [int(by_strategy[name][0]) for name in asked]
    rows = s.execute(
        select(Round.experiment_id, Query.round_id, Query.frame_id, Query.rank, Frame.key, Frame.path,
               Query.score, Frame.scenario, Frame.drive_id)
        .join(Query, Query.round_id == Round.id)
        .join(Frame, Frame.id == Query.frame_id)
        .where(Round.experiment_id.in_(ids), Round.round_index == round_index)
        .order_by(Round.experiment_id, Query.rank)
    ).all()
    stored = _round_frame_scores(s, {int(r.round_id) for r in rows})
    checkpoints = {
        int(e): (p, h) for e, p, h in s.execute(
            select(Round.experiment_id, Round.checkpoint_path, Round.checkpoint_sha256)
            .where(Round.experiment_id.in_(ids), Round.round_index == round_index - 1))
    }
    picked: dict[int, list[tuple[Any, ...]]] = {}
    for exp_id, round_id, frame_id, rank, key, path, query_score, scenario, drive in rows:
        score = _ranked_by(stored.get(int(round_id)), int(frame_id), query_score)
        picked.setdefault(int(exp_id), []).append((rank, key, path, score, scenario, drive))
    out = []
    for strategy in asked:
        exp_id, name = by_strategy[strategy]
        if int(exp_id) not in picked:
            notes.append(f"{name} has not selected round {round_index} yet: {strategy!r} not drawn")
            continue
        ckpt = checkpoints.get(int(exp_id), (None, None))
        for rank, key, path, score, scenario, drive in picked[int(exp_id)]:
            out.append((strategy, name, round_index, int(rank), key, path, score, scenario, drive, *ckpt))
    if not out:
        raise AlworkError(
            f"study {study!r}, seed {seed}: no round {round_index} has selected frames yet for "
            f"{', '.join(asked)} (run more of the study first)"
        )
    return pd.DataFrame(out, columns=PICK_COLUMNS), notes, int(seed)


def _round_frame_scores(s: Session, round_ids: Collection[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Round id -> ``(frame_ids [F] int64 ascending, scores [F] float64)``, the stored
    frame scores of those of ``round_ids`` that have any (array-path selections)."""
    if not round_ids:
        return {}
    rows = s.execute(
        select(FrameScore.round_id, FrameScore.frame_ids, FrameScore.scores)
        .where(FrameScore.round_id.in_(sorted(round_ids)))
    ).all()
    return {int(r): unpack_frame_scores(ids, values) for r, ids, values in rows}


def _ranked_by(stored: tuple[np.ndarray, np.ndarray] | None, frame_id: int, query_score: float | None) -> float:
    """The frame score the round ranked ``frame_id`` by: its stored frame score (``stored``
    as :func:`_round_frame_scores` gives one round's) where that is finite, else the
    query's own score (a heuristic's SQL top-k stores none: its query score is the
    heuristic's value); NaN where neither is there."""
    if stored is not None:
        ids, values = stored
        i = int(np.searchsorted(ids, frame_id))
        if i < ids.size and ids[i] == frame_id and math.isfinite(values[i]):
            return float(values[i])
    return math.nan if query_score is None else float(query_score)


def top_picks(picks: pd.DataFrame, top: int = 4) -> pd.DataFrame:
    """The ``top`` best-ranked rows of each strategy of ``picks`` (columns ``strategy`` and
    ``rank`` at least), strategies in their order of first appearance, ranks ascending.
    A strategy with fewer picks keeps them all."""
    if top < 1:
        raise AlworkError(f"gallery: top must be >= 1, got {top}")
    order = {s: i for i, s in enumerate(dict.fromkeys(picks["strategy"]))}
    ranked = picks.assign(_order=picks["strategy"].map(order)).sort_values(["_order", "rank"], kind="stable")
    return ranked.groupby("strategy", sort=False).head(top).drop(columns="_order").reset_index(drop=True)


# -- frames and the model -------------------------------------------------------------------


def _frame_source(path: str, frame_key: str) -> tuple[Path, str]:
    """``(split folder, frame id)`` of a frame row: ``path`` is its KITTI split folder,
    or in older rows the point cloud ``<split>/velodyne/<id>.bin`` itself."""
    p = Path(path)
    if p.suffix == ".bin":
        return p.parent.parent, p.stem
    return p, frame_key.rsplit("/", 1)[-1]


def load_panels(s: Session, picks: pd.DataFrame) -> dict[str, list[Panel]]:
    """Read, encode and MC-score every frame of ``picks`` (rows of :func:`round_picks`)
    with its experiment's checkpoint; strategy -> panels in row order.

    Raises:
        AlworkError: a checkpoint not stored, missing or changed since it was written; a
            frame's data missing or malformed (:class:`alwork.errors.DataError`).
    """
    from alwork.data.dataset import KittiDataset
    from alwork.experiment import experiment_settings
    from alwork.data.samples import load_sample, make_sample
    from alwork.model.train import load_detector

    datasets: dict[Path, KittiDataset] = {}
    models: dict[str, Any] = {}  # by checkpoint sha256: one seed's runs share round 0's weights
    panels: dict[str, list[Panel]] = {}
    for experiment, rows in picks.groupby("experiment", sort=False):
        settings = experiment_settings(s, str(experiment))
        first = rows.iloc[0]
        # verify_checkpoint reads only these three fields: a transient row carries them.
        stored = Round(round_index=int(first["round"]) - 1, checkpoint_path=first["checkpoint_path"],
                          checkpoint_sha256=first["checkpoint_sha256"])
        try:
            ckpt = verify_checkpoint(stored)
        except AlworkError as exc:
            raise AlworkError(f"{experiment}: {exc}") from None
        if first["checkpoint_sha256"] not in models:
            models[first["checkpoint_sha256"]] = load_detector(ckpt)[0]
        model = models[first["checkpoint_sha256"]]
        for row in rows.itertuples(index=False):
            root, fid = _frame_source(row.path, row.frame_key)
            if root not in datasets:
                datasets[root] = KittiDataset(root, require_labels=False)
            ds = datasets[root]
            points = ds.points(fid)
            if ds.has_labels(fid):
                sample = load_sample(ds, fid, settings.grid, settings.labels)
            else:  # a pool frame people have not labeled yet: points and detections only
                sample = make_sample(points, np.zeros((0, 7)), [], settings.grid, settings.labels, fid)
            boxes, p, mi = _mc_detections(model, sample, settings)
            panels.setdefault(row.strategy, []).append(Panel(
                strategy=row.strategy, rank=int(row.rank), frame_key=row.frame_key, score=float(row.score),
                scenario=_text(row.scenario), drive_id=_text(row.drive_id), grid=settings.grid, points=points,
                gt_boxes=sample.boxes, gt_ignored=sample.ignore, det_boxes=boxes, det_p=p, det_mi=mi,
            ))
    return panels


def _text(value: Any) -> str | None:
    """A nullable text column as read back through pandas (None or NaN: None)."""
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else str(value)


def _mc_detections(model: Any, sample: Any, settings: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(boxes [D, 7], p [D], mi [D])`` of one frame, as the round's scoring computed them:
    same sample count, mask seed and floor (mc_predict seeds each frame by its own id, so
    a batch of one gives what the scoring batch gave)."""
    import torch

    from alwork.uncertainty.mc import mc_predict

    sc = settings.scoring
    (frame,) = mc_predict(model, torch.from_numpy(sample.bev[None]), sc.mc_samples, settings.seed,
                          [sample.frame_id], score_threshold=sc.prob_floor)
    return (frame.boxes.numpy().astype(np.float64), frame.scores.numpy().astype(np.float64),
            frame.detection("mi").numpy().astype(np.float64))


# -- drawing ----------------------------------------------------------------------------------


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """BEV corners ``[K, 4, 2]`` (x, y metres) of boxes ``[K, 7]``: front-left, rear-left,
    rear-right, front-right, the bottom face of :func:`alwork.geometry.box_corners`."""
    from alwork.geometry import box_corners  # torch-backed: only a gallery that draws boxes loads it

    return box_corners(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))[:, :4, :2]


def _outline(ax: Any, box: np.ndarray, color: Any, linewidth: float, linestyle: str = "-") -> None:
    """A box's BEV outline and a tick from its centre to its front edge (the heading), in
    plot coordinates (horizontal y, vertical x)."""
    corners = bev_corners(box)[0]
    ax.add_patch(Polygon(corners[:, ::-1], closed=True, fill=False, edgecolor=color, linewidth=linewidth,
                         linestyle=linestyle))
    front = corners[[0, 3]].mean(axis=0)
    ax.plot([box[1], front[1]], [box[0], front[0]], color=color, linewidth=linewidth, linestyle=linestyle)


def draw_frame(
    ax: Any,
    points: np.ndarray,
    gt_boxes: np.ndarray,
    det_boxes: np.ndarray,
    det_mi: np.ndarray,
    *,
    grid: BevGrid | None = None,
    gt_ignored: np.ndarray | None = None,
    norm: Normalize | None = None,
    cmap: Colormap | None = None,
) -> ScalarMappable:
    """Draw one frame from above on ``ax``; returns the MI colour scale (for a colorbar).

    ``points [P, >=3]`` (metres, LiDAR frame) become an occupancy image on ``grid``'s cells
    (default :class:`BevGrid`), shaded by log point count, points outside its x, y or z
    range dropped as the detector drops them. ``gt_boxes [G, 7]`` are outlined in green (dotted where
    ``gt_ignored [G]``), ``det_boxes [D, 7]`` in the colour of ``det_mi [D]`` (nats) on
    ``norm`` (default 0 to the largest MI, at least 1e-6). Axes in metres with x (forward)
    up and y (left) to the left, as seen from above the car.
    """
    grid = grid or BevGrid()
    cmap = cmap or MI_CMAP
    det_mi = np.asarray(det_mi, dtype=np.float64).reshape(-1)
    if norm is None:
        norm = Normalize(0.0, max(float(det_mi.max()) if len(det_mi) else 0.0, 1e-6))
    (x0, x1), (y0, y1), (z0, z1) = grid.x_range, grid.y_range, grid.z_range
    pts = np.asarray(points, dtype=np.float64).reshape(len(points), -1)
    pts = pts[(pts[:, 2] >= z0) & (pts[:, 2] < z1)] if len(pts) else pts
    counts, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=(grid.height, grid.width),
                                  range=((x0, x1), (y0, y1)))
    # Rows along x, columns along y: the BEV tensor's layout. Any occupied cell is at
    # least light grey (a far car holds a handful of points, which a plain log scale
    # fades to white), the densest mid-grey, so that the outlines stay readable on top.
    peak = np.log1p(counts.max()) if counts.size and counts.max() > 0 else 1.0
    image = np.where(counts > 0, 0.3 + 0.5 * np.log1p(counts) / peak, 0.0)
    ax.imshow(image, origin="lower", extent=(y0, y1, x0, x1), cmap="Greys", vmin=0.0, vmax=1.0,
              interpolation="nearest")
    ax.set_xlim(y1, y0)  # +y (left) on the left
    ax.set_ylim(x0, x1)
    gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)
    ignored = np.zeros(len(gt), bool) if gt_ignored is None else np.asarray(gt_ignored, bool)
    for box, ign in zip(gt, ignored):
        _outline(ax, box, GT_COLOR, 1.0, ":" if ign else "-")
    dets = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 7)
    for i in np.argsort(det_mi, kind="stable"):  # the most uncertain drawn last, on top
        _outline(ax, dets[i], cmap(norm(det_mi[i])), 1.6)
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward)")
    return ScalarMappable(norm=norm, cmap=cmap)


def caption(panel: Panel) -> str:
    """A panel's title: rank and frame, the stored score, scenario and drive, counts."""
    score = f"{panel.score:.4g}" if math.isfinite(panel.score) else "n/a"
    drive = f"drive {panel.drive_id}" if panel.drive_id is not None else "no drive (i.i.d.)"
    mi = f"{panel.mean_mi:.3g}" if math.isfinite(panel.mean_mi) else "n/a"
    return (f"#{panel.rank} {panel.frame_key}\nscore {score} | {panel.scenario or 'scenario n/a'} | {drive}\n"
            f"GT {panel.n_gt}, det {len(panel.det_mi)}, mean MI {mi}")


def shared_norm(panels: Sequence[Panel]) -> Normalize:
    """One MI scale for every panel, so colours compare across strategies: 0 to the
    largest detection MI, or to ln 2 (the bound of a two-class MI) without detections."""
    values = [float(p.det_mi.max()) for p in panels if len(p.det_mi)]
    top = max(values) if values else 0.0
    return Normalize(0.0, top if top > 0 else math.log(2.0))


def plot_strategy(panels: Sequence[Panel], norm: Normalize | None = None, title: str = "") -> Figure:
    """One row of :func:`draw_frame` panels (one per element of ``panels``, all on one
    grid) with a shared MI colorbar."""
    if not panels:
        raise AlworkError("gallery: no frames to draw")
    norm = norm or shared_norm(panels)
    grid = panels[0].grid
    tall = (grid.x_range[1] - grid.x_range[0]) / (grid.y_range[1] - grid.y_range[0])
    fig = Figure(figsize=(3.3 * len(panels) + 1.2, 3.3 * tall + 1.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, len(panels), i + 1) for i in range(len(panels))]
    mappable = None
    for ax, p in zip(axes, panels):
        mappable = draw_frame(ax, p.points, p.gt_boxes, p.det_boxes, p.det_mi, grid=p.grid,
                              gt_ignored=p.gt_ignored, norm=norm)
        ax.set_title(caption(p), fontsize="small")
    fig.colorbar(mappable, ax=axes, shrink=0.85, label="detection MI (nats)")
    fig.suptitle(f"{title}green: ground truth (dotted: ignored); coloured: detections by MI", fontsize="medium")
    return fig


def gallery_table(panels: dict[str, list[Panel]]) -> pd.DataFrame:
    """One row per panel: :data:`TABLE_COLUMNS`."""
    rows = [(p.strategy, p.rank, p.frame_key, p.score, p.scenario, p.drive_id, p.n_gt, len(p.det_mi), p.mean_mi)
            for ps in panels.values() for p in ps]
    return pd.DataFrame(rows, columns=TABLE_COLUMNS)


def write_gallery(
    s: Session,
    study: str,
    out_dir: str | Path,
    seed: int | None = None,
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
    top: int = 4,
    round_index: int = 1,
) -> GalleryResult:
    """Draw the ``top`` best-ranked round-``round_index`` picks of each of ``strategies``
    (seed ``seed``, default the study's lowest) into ``out_dir/gallery_<strategy>.png``,
    one figure per strategy; see the module docstring for what a panel shows.

    Raises:
        AlworkError: no such study or seed, no strategy with a selected round yet, a
            missing or changed checkpoint, unreadable frame data. Nothing is written then.
    """
    picks, notes, seed = round_picks(s, study, seed, strategies, round_index)
    panels = load_panels(s, top_picks(picks, top))
    norm = shared_norm([p for ps in panels.values() for p in ps])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for strategy, ps in panels.items():
        fig = plot_strategy(ps, norm, f"{study}, seed {seed}: {strategy}'s top {len(ps)} of round {round_index}. ")
        path = out / f"gallery_{strategy}.png"
        save_png(fig, path)
        paths[strategy] = path
    return GalleryResult(seed, round_index, paths, gallery_table(panels), notes)
