"""A learned perception stage: two camera frames in, the object rows the policies read out.

The object-level actors read ``observation["objects"]``: the road users the frame shows, as
positions and velocities relative to the ego (``scenarios.base.ROAD_USER_FIELDS``). The simulator
gives that list exactly; this model estimates it from the pixels alone, so that a policy can drive
from the camera. It is a CenterNet-style detector (Zhou et al. 2019, "Objects as Points") sized
for a CPU:

- the policy state's two grayscale frames (older first) go through two 3x3 stride-2
  convolutions (edges and their motion between the frames are found at the pixel scale, the
  same everywhere) and two 3x3 convolutions at 4 pixels per cell, channels last;
- those features, upsampled to 2 pixels per cell and joined with the first convolution's (a
  U-Net skip), give the heads their grid: two pedestrians walking 1-2 m apart fall in cells of
  their own (at 4 pixels they shared one, or suppressed each other's peak);
- per cell, a heatmap for each kind (car, pedestrian) peaks at the cell holding a road user's
  centre; a regression gives the centre's position relative to the cell and the road user's
  velocity relative to the ego's (its motion between the two frames), trained on the 3x3 cells
  around a car's centre (``car_cells``), so that a peak a cell off still decodes to the centre
  (each road user weighs the same in the loss);
- the ego's own velocity (the frames are world-aligned, so the ego's heading turns it) comes from
  the features at the ego's cells and its odometer speed, and is added to every relative velocity;
- decoding keeps the car heatmap's local maxima above ``threshold`` and takes a car's centre and
  velocity as the score-weighted mean of what the cells around its peak regress (their votes);
  of pedestrians it keeps every cell above ``pedestrian_threshold`` (no local-maximum test: two
  pedestrians walking a metre apart lie in adjacent cells, and one's peak hid the other's); it
  merges detections of a kind within ``MERGE_RADIUS_M`` and gives the nearest in the
  ``(rows, 5)`` layout of ``observation["objects"]``; ``Tracker`` then smooths the velocities
  over an episode.

A road user whose centre lies outside the frame (a car half in view) is assigned the border cell
nearest its centre, with an offset beyond the cell. Policies know no simulator: the camera's
geometry comes in :class:`PerceptionConfig`.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from policies.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    read_marked_config,
    resolve,
    write_atomically,
)

FORMAT = "pta-rlhg-perception"
"""Value of ``format`` in a perception checkpoint's ``config.json``."""
FORMAT_VERSION = 1

KINDS = ("car", "pedestrian")
"""The heatmap channels, in the order of the object rows' ``kind`` (0 car, 1 pedestrian)."""
MERGE_RADIUS_M = (2.0, 0.5)
"""Per kind, detections closer than this [m] are one road user (the best-scored is kept): a car
spans several cells whose offsets all point at its centre, and two cars' centres are further apart
than 2 m; pedestrians closer than 0.5 m are one blob in the frame."""


@dataclass
class PerceptionConfig:
    """The camera the model reads and the detector's size."""

    width: int = 80
    """Frame width [px]."""
    height: int = 45
    """Frame height [px]."""
    scaling: float = 1.75
    """Pixels per metre."""
    centering: tuple[float, float] = (0.3, 0.5)
    """Where the ego sits in the frame, as fractions of width and height."""
    stride: int = 2
    """Pixels per cell side of the heads' grid (2: the first stride-2 convolution's)."""
    channels: int = 32
    """Feature channels of the cell grid."""
    rows: int = 16
    """Rows of the object table (``ROAD_USER_ROWS``)."""
    position_scale: float = 40.0
    """Metres per unit of the rows' ``dx, dy``."""
    velocity_scale: float = 10.0
    """m/s per unit of the rows' ``vx, vy`` (and of the ego's speed input)."""
    threshold: float = 0.3
    """Car heatmap score above which a local maximum is a detection."""
    pedestrian_threshold: float = 0.5
    """Pedestrian heatmap score above which a cell is a detection: every such cell, not only
    the local maxima (two pedestrians a metre apart lie in adjacent cells)."""
    sigma: float = 0.75
    """Std of the Gaussian around each centre cell in the training heatmap [cells]."""
    car_cells: int = 1
    """Cells each way around a car's centre cell whose regression is trained to point at its
    centre (1: the 3x3 around it), so that a peak a cell off decodes to the centre."""

    def __post_init__(self) -> None:
        if min(self.width, self.height, self.channels, self.rows) < 1:
            raise ValueError("width, height, channels and rows must be at least 1")
        if self.stride != 2:
            raise ValueError(f"the heads' cells are 2 pixels, got stride {self.stride}")
        for name in ("threshold", "pedestrian_threshold"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in (0, 1), got {getattr(self, name)}")

    @property
    def grid(self) -> tuple[int, int]:
        """Cells ``(rows, columns)`` of the heatmap (the frame padded to whole cells)."""
        return _conv_out(self.height), _conv_out(self.width)

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """The ego's position in the frame, ``(x, y)`` pixels."""
        return self.centering[0] * self.width, self.centering[1] * self.height

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> PerceptionConfig:
        values = dict(values)
        values["centering"] = tuple(values["centering"])
        return cls(**values)


def _conv_out(size: int) -> int:
    """Output size of a 3x3, stride-2, padding-1 convolution."""
    return (size - 1) // 2 + 1


class PerceptionModel(nn.Module):
    """``forward(frames, speed)`` -> heatmap logits ``(B, 2, h, w)``, regression ``(B, 4, h,
    w)`` (centre offset in the cell [cells], velocity relative to the ego / ``velocity_scale``)
    and the ego's velocity ``(B, 2)`` / ``velocity_scale``; :meth:`detect` decodes them into
    object rows. ``frames`` is the paper's policy state: ``(B, 2, H, W)`` uint8 grayscale, older
    frame first (``scenarios.state.policy_state``)."""

    def __init__(self, config: PerceptionConfig) -> None:
        super().__init__()
        self.config = config
        c = config.channels
        self.fine = nn.Sequential(nn.Conv2d(2, c // 2, 3, stride=2, padding=1), nn.ReLU())
        self.coarse = nn.Conv2d(c // 2, c, 3, stride=2, padding=1)
        self.body = nn.Sequential(
            nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=1),
            nn.ReLU(),
        )
        self.fuse = nn.Sequential(nn.Conv2d(c + c // 2, c, 1), nn.ReLU())
        self.heads = nn.Conv2d(c, len(KINDS) + 4, 1)
        with torch.no_grad():  # CenterNet's prior: few cells hold a centre
            self.heads.bias[: len(KINDS)].fill_(-4.0)
        h, w = _conv_out(config.grid[0]), _conv_out(config.grid[1])  # the coarse grid
        ex, ey = config.ego_pixel
        col, row = min(int(ex // 4), w - 1), min(int(ey // 4), h - 1)
        self.ego_cells = (slice(max(row - 1, 0), row + 2), slice(max(col - 1, 0), col + 2))
        ego_inputs = (
            c
            * (self.ego_cells[0].stop - self.ego_cells[0].start)
            * (self.ego_cells[1].stop - self.ego_cells[1].start)
        )
        self.ego_head = nn.Sequential(nn.Linear(ego_inputs + 1, 64), nn.ReLU(), nn.Linear(64, 2))
        self.to(memory_format=torch.channels_last)

    def forward(
        self, frames: torch.Tensor, speed: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pixels = frames.float().mul_(1.0 / 255.0).contiguous(memory_format=torch.channels_last)
        fine = self.fine(pixels)
        coarse = self.body(self.coarse(fine))
        h, w = fine.shape[-2:]
        up = F.interpolate(coarse, scale_factor=2.0, mode="nearest")[:, :, :h, :w]
        out = self.heads(self.fuse(torch.cat([up, fine], dim=1)))
        ego = coarse[:, :, self.ego_cells[0], self.ego_cells[1]].flatten(1)
        speed = speed.reshape(-1, 1).float() / self.config.velocity_scale
        ego_velocity = self.ego_head(torch.cat([ego, speed], dim=1))
        return out[:, : len(KINDS)], out[:, len(KINDS) :], ego_velocity

    @torch.inference_mode()
    def detect(self, frames: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """Object rows ``(B, rows, 5)`` float32 (``dx, dy, vx, vy, kind``, nearest first, empty
        rows' kind -1) from ``(B, 2, H, W)`` uint8 frames and the ego's speed ``(B,)`` [m/s]."""
        heatmap, regression, ego_velocity = self(frames, speed)
        return decode(heatmap, regression, ego_velocity, self.config)

    def detect_numpy(self, state: np.ndarray, speed: float) -> tuple[np.ndarray, np.ndarray]:
        """One policy state (``(2, H, W)`` uint8) and speed [m/s] -> the ``(rows, 5)`` float32
        rows and the ego's estimated world velocity ``(2,)`` [m/s]."""
        frames = torch.from_numpy(np.ascontiguousarray(state))[None]
        with torch.inference_mode():
            heatmap, regression, ego = self(frames, torch.tensor([speed], dtype=torch.float32))
            rows = decode(heatmap, regression, ego, self.config)[0].numpy()
        return rows, ego[0].numpy() * self.config.velocity_scale


def decode(
    heatmap: torch.Tensor,
    regression: torch.Tensor,
    ego_velocity: torch.Tensor,
    config: PerceptionConfig,
    candidates: int = 32,
) -> torch.Tensor:
    """The model's outputs -> object rows ``(B, rows, 5)``: per kind, the cells that may hold a
    centre (the car heatmap's 3x3 local maxima, every pedestrian cell) whose score passes the
    kind's threshold (at most the ``candidates`` best of each kind), merged within
    ``MERGE_RADIUS_M``, the ``rows`` nearest to the ego, in one batched pass."""
    score = torch.sigmoid(heatmap)
    local = score == F.max_pool2d(score, 3, stride=1, padding=1)
    local[:, 1] = True  # pedestrians a metre apart lie in adjacent cells: merged below
    peaks = score * local
    b, kinds, h, w = peaks.shape
    best, cell = peaks.reshape(b, kinds, h * w).topk(min(candidates, h * w), dim=2)
    kind = torch.arange(kinds).reshape(1, kinds, 1).expand_as(cell).reshape(b, -1)
    best, cell = best.reshape(b, -1), cell.reshape(b, -1)  # each kind's best first
    row, col = cell // w, cell % w
    values = regression.reshape(b, 4, h * w).gather(2, cell[:, None].expand(b, 4, -1))
    if config.car_cells > 0:  # a car's centre and velocity: its cells' votes, by their scores
        voted = _car_votes(score[:, 0], regression, row, col, config.car_cells)
        values = torch.where((kind == 0)[:, None], voted, values)
    s, (ex, ey) = config.stride, config.ego_pixel
    metres = config.scaling * config.position_scale
    dx = ((col + values[:, 0]) * s - ex) / metres
    dy = ((row + values[:, 1]) * s - ey) / metres
    vx = values[:, 2] + ego_velocity[:, :1]
    vy = values[:, 3] + ego_velocity[:, 1:]
    kept = best > torch.tensor([config.threshold, config.pedestrian_threshold])[kind]
    # each kind's candidates come best first: drop one that a better one of its kind lies
    # within reach of
    gap = torch.hypot(dx[:, :, None] - dx[:, None, :], dy[:, :, None] - dy[:, None, :])
    radius = torch.tensor(MERGE_RADIUS_M)[kind] / config.position_scale
    better = torch.ones_like(gap, dtype=torch.bool).triu(1).transpose(1, 2)  # [i, j]: j before i
    same = kind[:, :, None] == kind[:, None, :]
    covered = better & same & kept[:, None, :] & (gap < radius[:, :, None])
    kept = kept & ~covered.any(dim=2)
    distance = torch.where(kept, dx**2 + dy**2, torch.full_like(dx, float("inf")))
    order = distance.argsort(dim=1)[:, : config.rows]
    found = torch.stack([dx, dy, vx, vy, kind.to(dx.dtype)], dim=2)
    found = found.gather(1, order[:, :, None].expand(-1, -1, 5))
    found[~kept.gather(1, order)] = torch.tensor([0.0, 0.0, 0.0, 0.0, -1.0])
    if found.shape[1] < config.rows:  # a grid smaller than the table
        empty = torch.zeros(b, config.rows - found.shape[1], 5)
        empty[:, :, 4] = -1.0
        found = torch.cat([found, empty], dim=1)
    return found.float()


def _car_votes(
    score: torch.Tensor, regression: torch.Tensor, row: torch.Tensor, col: torch.Tensor, reach: int
) -> torch.Tensor:
    """At each candidate cell ``(row, col)`` ``(B, n)``: the mean of the car centres (as offsets
    from that cell) and velocities that the cells within ``reach`` of it regress, weighted by
    their car scores ``(B, h, w)``; ``(B, 4, n)`` like the regression gathered at the cell. The
    cells around a car's centre are trained to point at it (:func:`targets`), and their mean is
    less noisy than one cell's estimate."""
    b, h, w = score.shape
    steps = torch.arange(-reach, reach + 1)
    dr, dc = (t.reshape(1, 1, -1) for t in torch.meshgrid(steps, steps, indexing="ij"))
    rows, cols = row[:, :, None] + dr, col[:, :, None] + dc  # (B, n, k)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    cells = (rows.clamp(0, h - 1) * w + cols.clamp(0, w - 1)).reshape(b, -1)
    weight = score.reshape(b, -1).gather(1, cells).reshape(rows.shape) * inside
    votes = regression.reshape(b, 4, -1).gather(2, cells[:, None].expand(b, 4, -1))
    votes = votes.reshape(b, 4, *rows.shape[1:])  # (B, 4, n, k)
    # a neighbour's centre offset, moved to the candidate's cell
    shift = torch.stack([dc.expand_as(rows), dr.expand_as(rows)], dim=1).to(votes.dtype)
    votes = torch.cat([votes[:, :2] + shift, votes[:, 2:]], dim=1)
    total = weight[:, None].clamp(min=0)
    return (votes * total).sum(-1) / total.sum(-1).clamp(min=1e-6)


def targets(
    objects: np.ndarray, ego_velocity: np.ndarray, config: PerceptionConfig
) -> dict[str, np.ndarray]:
    """Training targets from the exact object rows ``(B, rows, 5)`` and the ego's world velocity
    ``(B, 2)`` [m/s]: ``heatmap`` (B, 2, h, w) Gaussians around each centre cell (1 at the cell),
    and per regressed cell its ``index`` (sample, row, column), ``kind``, ``offset`` to the road
    user's centre [cells], ``velocity`` relative to the ego / ``velocity_scale``, ``centre``
    (whether it is the centre cell) and ``weight`` (1 / its road user's cells). A car's
    regression is trained on the cells within ``car_cells`` of its centre cell (a cell shared by
    two cars goes to the nearer centre), so that a heatmap peak a cell off its centre still
    decodes to it; a pedestrian's on its cell."""
    h, w = config.grid
    s, (ex, ey) = config.stride, config.ego_pixel
    heatmap = np.zeros((len(objects), len(KINDS), h, w), np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    entries: list[tuple] = []
    user = 0  # a running id of the road users, to weigh each one's cells together
    for i, table in enumerate(np.asarray(objects, np.float32)):
        cells: dict[tuple[int, int, int], tuple] = {}  # (kind, row, col) -> nearest's entry
        for dx, dy, vx, vy, kind in table[table[:, 4] >= 0]:
            x = ex + dx * config.position_scale * config.scaling
            y = ey + dy * config.position_scale * config.scaling
            col = int(np.clip(x // s, 0, w - 1))
            row = int(np.clip(y // s, 0, h - 1))
            k = int(kind)
            gauss = np.exp(-((xx - col) ** 2 + (yy - row) ** 2) / (2 * config.sigma**2))
            heatmap[i, k] = np.maximum(heatmap[i, k], gauss)
            relative = np.array([vx, vy]) - ego_velocity[i] / config.velocity_scale
            reach = config.car_cells if k == 0 else 0
            for r in range(max(row - reach, 0), min(row + reach, h - 1) + 1):
                for c in range(max(col - reach, 0), min(col + reach, w - 1) + 1):
                    offset = (x / s - c, y / s - r)
                    distance = offset[0] ** 2 + offset[1] ** 2
                    centre = (r, c) == (row, col)
                    known = cells.get((k, r, c))
                    if known is None or (centre, -distance) > (known[5], -known[6]):
                        cells[(k, r, c)] = ((i, r, c), k, offset, relative, user, centre, distance)
            user += 1
        entries += list(cells.values())
    return {
        "heatmap": heatmap,
        "index": np.asarray([e[0] for e in entries], np.int64).reshape(-1, 3),
        "kind": np.asarray([e[1] for e in entries], np.int64),
        "offset": np.asarray([e[2] for e in entries], np.float32).reshape(-1, 2),
        "velocity": np.asarray([e[3] for e in entries], np.float32).reshape(-1, 2),
        "centre": np.asarray([e[5] for e in entries], bool),
        "weight": _per_user_weights([e[4] for e in entries]),
    }


def _per_user_weights(users: list[int]) -> np.ndarray:
    """1 / (the cells of its road user) per entry: every road user weighs the same in the
    regression losses, whichever number of cells it is trained on."""
    ids = np.asarray(users, np.int64)
    if len(ids) == 0:
        return np.zeros(0, np.float32)
    _, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
    return (1.0 / counts[inverse]).astype(np.float32)


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), normalised by the centres."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    centre = target.eq(1.0).float()
    positive = -((1 - p) ** 2) * torch.log(p) * centre
    negative = -((1 - target) ** 4) * p**2 * torch.log(1 - p) * (1 - centre)
    return (positive.sum() + negative.sum()) / centre.sum().clamp(min=1.0)


def perception_loss(
    model: PerceptionModel,
    frames: torch.Tensor,
    speed: torch.Tensor,
    target: dict[str, torch.Tensor],
    ego_velocity: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Heatmap focal loss, plus L1 on each road user's centre offset and on its absolute
    velocity (the relative head plus the ego head) and on the ego's velocity, which the frames'
    world alignment lets the ego cells read."""
    heatmap, regression, ego = model(frames, speed)
    loss_heatmap = focal_loss(heatmap, target["heatmap"])
    terms = {"heatmap": loss_heatmap.item()}
    loss = loss_heatmap
    if len(target["index"]):
        i, row, col = target["index"].unbind(1)
        predicted = regression[i, :, row, col]
        weight = target["weight"][:, None] / target["weight"].sum()  # each road user alike

        def l1(value: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
            return ((value - goal).abs() * weight).sum() / value.shape[1]

        loss_offset = l1(predicted[:, :2], target["offset"])
        scaled_ego = ego_velocity / model.config.velocity_scale
        absolute = predicted[:, 2:] + ego[i]
        loss_velocity = l1(absolute, target["velocity"] + scaled_ego[i])
        loss = loss + loss_offset + loss_velocity
        terms.update(offset=loss_offset.item(), velocity=loss_velocity.item())
    loss_ego = F.l1_loss(ego, ego_velocity / model.config.velocity_scale)
    terms["ego"] = loss_ego.item()
    return loss + loss_ego, terms


def save_perception(
    model: PerceptionModel, path: str | os.PathLike, extra: dict | None = None
) -> Path:
    """Write ``model`` as ``config.json`` (the :class:`PerceptionConfig`, the format marker and
    ``extra``, e.g. what it was trained on) and ``model.safetensors``; returns the folder."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    config = {"format": FORMAT, "format_version": FORMAT_VERSION, **model.config.to_dict()}
    if extra:
        config["trained"] = extra
    text = json.dumps(config, indent=2) + "\n"
    write_atomically(
        folder / WEIGHTS_FILE, lambda t: save_file(weights, t, metadata={"format": "pt"})
    )
    write_atomically(folder / CONFIG_FILE, lambda t: t.write_text(text))
    return folder


def load_perception(path_or_repo_id: str | os.PathLike) -> PerceptionModel:
    """The perception model saved at a folder or Hub repo id, in eval mode, with ``trained``
    (what it was trained on); a missing, foreign or corrupt checkpoint raises
    :class:`CheckpointError` naming the path."""
    folder = resolve(path_or_repo_id)
    values = read_marked_config(folder, FORMAT, FORMAT_VERSION, "perception checkpoint")
    trained = values.pop("trained", {})
    try:
        with torch.random.fork_rng(devices=[]):  # loading leaves the caller's draws as they were
            model = PerceptionModel(PerceptionConfig.from_dict(values))
        model.load_state_dict(load_file(folder / WEIGHTS_FILE))
    except FileNotFoundError as error:
        raise CheckpointError(f"{folder / WEIGHTS_FILE} is missing") from error
    except (TypeError, ValueError, KeyError, RuntimeError, SafetensorError) as error:
        raise CheckpointError(f"{folder} holds an invalid perception model: {error}") from error
    model.trained = trained  # what save_perception's ``extra`` recorded (its scenario, frames)
    model.source = str(path_or_repo_id)  # where it was loaded from, for the records
    return model.eval()


BUNDLED = "perception"
"""The subfolder of a policy checkpoint that holds the perception model it drives with."""


def bundle(model: str | os.PathLike, policy_folder: str | os.PathLike) -> Path:
    """Copy the perception checkpoint ``model`` (folder or Hub id) into the policy checkpoint
    folder's ``perception/``, so that the policy travels (and is pushed) with what it reads;
    a model that does not load raises :class:`CheckpointError` first."""
    load_perception(model)
    source = resolve(model)
    target = Path(policy_folder) / BUNDLED
    if source.resolve() == target.resolve():
        return target
    target.mkdir(parents=True, exist_ok=True)
    for name in (WEIGHTS_FILE, CONFIG_FILE):  # the config last: it marks a whole copy
        data = (source / name).read_bytes()
        write_atomically(target / name, lambda t, data=data: t.write_bytes(data))
    return target


def bundled_perception(policy: str | os.PathLike) -> Path | None:
    """The perception model bundled with a policy checkpoint (folder or Hub id), or None."""
    folder = resolve(policy) / BUNDLED
    return folder if (folder / CONFIG_FILE).exists() else None


class Tracker:
    """Velocities filtered over an episode's frames, as a detector's tracker does.

    Two frames 0.2 s apart at 2 pixels per metre leave a road user's displacement quantised to
    half a metre, so one frame pair's velocity is a metre per second or more off. The tracker
    keeps a constant-velocity Kalman filter per road user (per axis: its position relative to
    the ego and its world velocity, one covariance shared by both axes): each step it predicts
    the tracks forward by their velocity less the ego's own motion, matches each detection to
    the nearest unused track of its kind within ``gate`` metres, and updates the track with the
    detection's position (std ``position_noise``) and the model's velocity (std
    ``velocity_noise``), with ``acceleration_noise`` of process noise. A detection that matches
    no track starts one from its own measurements; a track no detection matches ends. A track
    seen for a second converges to the velocity its positions give, a few tenths of a metre per
    second off. Works on the rows of :func:`decode`; only the velocities are replaced.
    """

    def __init__(
        self,
        config: PerceptionConfig,
        interval: float = 0.2,
        gate: float = 2.0,
        position_noise: float = 0.3,
        velocity_noise: float = 1.5,
        acceleration_noise: float = 1.0,
    ) -> None:
        self.config, self.interval, self.gate = config, interval, gate
        dt = interval
        self.transition = np.array([[1.0, dt], [0.0, 1.0]])
        self.process = acceleration_noise**2 * np.array(
            [[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]
        )
        self.measurement = np.diag([position_noise**2, velocity_noise**2])
        self.reset()

    def reset(self) -> None:
        """Forget the tracks (a new episode)."""
        self.kinds = np.zeros(0)
        self.positions = np.zeros((0, 2))  # relative to the ego [m]
        self.velocities = np.zeros((0, 2))  # world [m/s]
        self.covariances = np.zeros((0, 2, 2))  # of (position, velocity), per axis

    def __call__(self, rows: np.ndarray, ego_velocity: np.ndarray) -> np.ndarray:
        """``rows`` (rows, 5) of this step and the ego's world velocity [m/s] -> the rows with
        tracked velocities."""
        p, v = self.config.position_scale, self.config.velocity_scale
        out = rows.copy()
        shown = np.flatnonzero(out[:, 4] >= 0)
        measured_p, measured_v = out[shown, :2] * p, out[shown, 2:4] * v
        # predict every track one interval on
        predicted = self.positions + (self.velocities - ego_velocity) * self.interval
        velocities = self.velocities
        f = self.transition
        covariances = f @ self.covariances @ f.T + self.process
        # match each detection to the nearest unused track of its kind within the gate
        track = np.full(len(shown), -1)
        used: set[int] = set()
        for n, j in enumerate(shown):
            same = np.flatnonzero(self.kinds == out[j, 4])
            if len(same) == 0:
                continue
            distance = np.linalg.norm(predicted[same] - measured_p[n], axis=1)
            for i in same[np.argsort(distance)]:
                if i in used:
                    continue
                if np.linalg.norm(predicted[i] - measured_p[n]) <= self.gate:
                    track[n] = i
                    used.add(i)
                break
        # update the matched tracks; start new ones at the measurements
        new_p, new_v = measured_p.copy(), measured_v.copy()
        new_c = np.repeat(self.measurement[None], len(shown), axis=0)
        matched = np.flatnonzero(track >= 0)
        if len(matched):
            i = track[matched]
            prior = covariances[i]
            gain = prior @ np.linalg.inv(prior + self.measurement)
            state = np.stack([predicted[i], velocities[i]], axis=1)  # (n, 2 [p, v], 2 axes)
            z = np.stack([measured_p[matched], measured_v[matched]], axis=1)
            state = state + gain @ (z - state)
            new_p[matched], new_v[matched] = state[:, 0], state[:, 1]
            new_c[matched] = (np.eye(2) - gain) @ prior
        self.kinds = out[shown, 4].copy()
        self.positions, self.velocities, self.covariances = new_p, new_v, new_c
        out[shown, 2:4] = new_v / v
        return out


def detect_frames(
    model: PerceptionModel, states: np.ndarray, speeds: np.ndarray, batch_size: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """Detections of many policy states at once, in batches: ``states`` (N, 2, H, W) uint8,
    ``speeds`` (N,) odometer speeds [m/s] -> the rows of each frame pair alone (N, rows, 5)
    float32 and the ego's estimated world velocity (N, 2) [m/s]."""
    n = len(states)
    rows = np.empty((n, model.config.rows, 5), np.float32)
    ego = np.empty((n, 2), np.float32)
    model.eval()
    with torch.inference_mode():
        for start in range(0, n, batch_size):
            part = slice(start, start + batch_size)
            frames = torch.from_numpy(np.ascontiguousarray(states[part]))
            speed = torch.as_tensor(np.asarray(speeds[part], np.float32))
            heatmap, regression, ego_velocity = model(frames, speed)
            rows[part] = decode(heatmap, regression, ego_velocity, model.config).numpy()
            ego[part] = ego_velocity.numpy() * model.config.velocity_scale
    return rows, ego


def track_episodes(
    rows: np.ndarray, ego: np.ndarray, episodes: np.ndarray, config: PerceptionConfig
) -> np.ndarray:
    """:func:`detect_frames`' rows with the velocities a :class:`Tracker` gives over each
    episode (``episodes``: each step's episode, its steps in order, together), as it does while
    driving; a new array."""
    tracker, tracked = Tracker(config), np.empty_like(rows)
    episodes = np.asarray(episodes)
    for i in range(len(rows)):
        if i == 0 or episodes[i] != episodes[i - 1]:
            tracker.reset()
        tracked[i] = tracker(rows[i], ego[i])
    return tracked


def detect_episodes(
    model: PerceptionModel,
    states: np.ndarray,
    speeds: np.ndarray,
    episodes: np.ndarray,
    batch_size: int = 256,
) -> np.ndarray:
    """The rows a driving agent gets step by step (``pipeline.agent.PolicyAgent``), for every
    step of recorded episodes at once (:func:`detect_frames`, then :func:`track_episodes`)."""
    rows, ego = detect_frames(model, states, speeds, batch_size)
    return track_episodes(rows, ego, episodes, model.config)
