"""Training loop for the deformers over in-memory arrays (paper, "Training Objective" and
"Implementation and Training Details").

Loss = node MSE + lambda * temporal smoothness between consecutive frames of one sequence;
Adam at 1e-3 with cosine decay; early stopping on validation loss (validation split by
sequence); Gaussian noise on the sensor input; seeded. A run directory holds::

    RUN_DIR/last.safetensors + last.json   model + optimiser state after the latest epoch (resume)
    RUN_DIR/best.safetensors + best.json   the best-validation model (what a deformer stage loads)
    RUN_DIR/metrics.csv                    one row per epoch
    RUN_DIR/loss_curve.png                 train / validation loss per epoch

Calling :func:`train` again on the same RUN_DIR resumes after the last finished epoch and
gives the same result as one uninterrupted run (every epoch draws its randomness from
``seed`` and the epoch number alone).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from tactoflow.errors import TactoflowError
from tactoflow.learn.augment import narrow_body_factors
from tactoflow.learn.checkpoint import load_checkpoint, save_checkpoint
from tactoflow.learn.models import MODEL_KINDS, build_model, check_time_mode

METRIC_FIELDS = (
    "epoch", "lr", "train_loss", "train_mse", "train_smooth", "val_loss", "val_mse",
    "val_rmse_mm", "best", "seconds",
)  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Training hyper-parameters (defaults follow the paper where it gives them).

    noise_std is in units of each taxel's standard deviation over the training frames.
    window: frames are drawn as runs of this many consecutive frames of one sequence, so
    each batch has consecutive pairs for the smoothness term.
    """

    kind: str = "gat"
    model: dict[str, Any] = field(default_factory=dict)  # constructor kwargs, e.g. {"hidden": 64}
    time_mode: str = "off"
    phase_period_s: float | None = None  # required for time_mode="phase"
    epochs: int = 100
    batch_size: int = 16
    window: int = 8
    lr: float = 1e-3
    smooth_lambda: float = 0.1
    noise_std: float = 0.05
    val_fraction: float = 0.2
    patience: int = 10
    min_delta: float = 0.0
    seed: int = 0
    #: train frames drawn per epoch (whole windows, reshuffled every epoch); None = all of them.
    #: Caps an epoch's cost so the 100-epoch schedule fits a time budget.
    frames_per_epoch: int | None = None
    #: validation frames (whole windows, one fixed seeded choice for the run); None = all.
    val_frames: int | None = None
    #: kind "gat" with gradients on: "pyg" = the PyTorch Geometric layers, "fast" = their tested
    #: differentiable twins (same arithmetic, fewer scatter ops; GATCageDeformer.train_path)
    gat_path: str = "pyg"
    #: kind "gat" with gat_path "fast": compile the training forward with torch.compile (inductor,
    #: C++ via the system compiler): ~2.7x cheaper steps at hidden 256 on the CPU after a ~1 min
    #: first step; falls back to eager, with a warning, where compilation fails
    compile: bool = False
    #: narrow-body augmentation (tactoflow.learn.augment, docs/training.md "Narrow bodies"): the
    #: share of the bend frames drawn in each batch that are read as if the patch wrapped a body
    #: narrow_body_width_mm wide (uniform in [lo, hi]) whose side faces read narrow_body_side
    #: (uniform in [lo, hi]) of the bent face; 0 = off. Needs train(bend_span_deg=, taxel_uv=).
    narrow_body: float = 0.0
    narrow_body_width_mm: tuple[float, float] = (14.0, 26.0)
    narrow_body_side: tuple[float, float] = (0.3, 0.8)
    threads: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise TactoflowError(f"TrainConfig.kind {self.kind!r} is not one of {', '.join(MODEL_KINDS)}")
        check_time_mode(self.time_mode)
        if self.time_mode == "phase" and not (self.phase_period_s and self.phase_period_s > 0):
            raise TactoflowError('TrainConfig.phase_period_s must be > 0 seconds for time_mode="phase"')
        for name in ("epochs", "batch_size", "window", "patience"):
            if getattr(self, name) < 1:
                raise TactoflowError(f"TrainConfig.{name}={getattr(self, name)} must be >= 1")
        for name in ("frames_per_epoch", "val_frames"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise TactoflowError(f"TrainConfig.{name}={v} must be >= 1 or null (all frames)")
        if not 0.0 <= self.val_fraction < 1.0:
            raise TactoflowError(f"TrainConfig.val_fraction={self.val_fraction} must be in [0, 1)")
        if not isinstance(self.compile, bool):
            raise TactoflowError(f"TrainConfig.compile={self.compile!r} must be true or false")
        if self.gat_path not in ("pyg", "fast"):
            raise TactoflowError(f"TrainConfig.gat_path={self.gat_path!r} is not one of 'pyg', 'fast'")
        if self.lr <= 0 or self.smooth_lambda < 0 or self.noise_std < 0:
            raise TactoflowError("TrainConfig.lr must be > 0, smooth_lambda and noise_std >= 0")
        if not 0.0 <= self.narrow_body <= 1.0:
            raise TactoflowError(f"TrainConfig.narrow_body={self.narrow_body} must be a share in [0, 1] (0 = off)")
        for name, lo_min, hi_max in (("narrow_body_width_mm", 0.0, math.inf), ("narrow_body_side", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(a, (int, float)) for a in v)
                    and lo_min <= v[0] <= v[1] <= hi_max and (name == "narrow_body_side" or v[0] > 0)):
                rng = "0 < lo <= hi" if name == "narrow_body_width_mm" else "0 <= lo <= hi <= 1"
                raise TactoflowError(f"TrainConfig.{name}={v!r} must be a range [lo, hi] with {rng}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))  # frozen: the normalised form


@dataclass
class TrainResult:
    best_checkpoint: Path  # RUN_DIR/best.safetensors
    last_checkpoint: Path
    history: list[dict[str, float]]
    best_val_loss: float
    best_epoch: int
    stopped_early: bool


def time_input(
    times: np.ndarray,  # [T] seconds
    seq_ids: np.ndarray,  # [T]
    time_mode: str,
    phase_period_s: float | None = None,
) -> np.ndarray:  # [T] float32
    """The model's time input t for each frame (see ``tactoflow.learn.models.TIME_MODES``).

    normalised: (time - sequence start) / sequence duration, in [0, 1];
    phase: ((time - sequence start) / phase_period_s) mod 1, which a live stage computes the
    same way from the time since it started; off: zeros.
    """
    check_time_mode(time_mode)
    times = np.asarray(times, dtype=np.float64)
    out = np.zeros(times.shape, dtype=np.float64)
    if time_mode == "off":
        return out.astype(np.float32)
    for s in np.unique(seq_ids):
        m = seq_ids == s
        t0 = times[m].min()
        if time_mode == "normalised":
            span = times[m].max() - t0
            out[m] = (times[m] - t0) / span if span > 0 else 0.0
        else:
            out[m] = np.mod((times[m] - t0) / float(phase_period_s), 1.0)
    return out.astype(np.float32)


def _check_data(frames, labels, seq_ids, times) -> None:
    if labels is None or np.size(labels) == 0:
        raise TactoflowError(
            "the dataset has no ground truth (no cage labels); record it with ground-truth "
            "deformation (simulation or 4DGS) and compute cage labels before training"
        )
    if frames.ndim != 3:
        raise TactoflowError(f"frames have shape {frames.shape}, expected [T, H, W]")
    t = frames.shape[0]
    if labels.ndim != 3 or labels.shape[0] != t or labels.shape[2] != 3:
        raise TactoflowError(f"labels have shape {labels.shape}, expected [T={t}, C, 3] (mm)")
    if seq_ids.shape != (t,) or times.shape != (t,):
        raise TactoflowError(
            f"seq_ids {seq_ids.shape} and times {times.shape} must both be [T={t}]"
        )
    for name, arr in (("frames", frames), ("labels", labels), ("times", times)):
        bad = int((~np.isfinite(arr)).sum())
        if bad:
            raise TactoflowError(f"{name} contain {bad} non-finite values; clean the dataset first")


def split_by_sequence(seq_ids: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) unique sequence ids; at least one sequence in each when val_fraction > 0."""
    uniq = np.unique(seq_ids)
    if val_fraction == 0:
        return uniq, uniq[:0]
    if uniq.size < 2:
        raise TactoflowError(
            f"validation split by sequence needs >= 2 sequences, the dataset has {uniq.size}; "
            "record more sequences or set val_fraction=0 (no early stopping)"
        )
    perm = np.random.default_rng(seed).permutation(uniq)
    n_val = min(max(1, round(val_fraction * uniq.size)), uniq.size - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _runs(order: np.ndarray, seq_sorted: np.ndarray) -> list[np.ndarray]:
    """Split time-ordered frame indices into one array per sequence."""
    cut = np.flatnonzero(np.diff(seq_sorted)) + 1
    return [r for r in np.split(order, cut) if r.size]


def _epoch_batches(runs: list[np.ndarray], window: int, batch_size: int, gen: torch.Generator,
                   max_frames: int | None = None):
    """Shuffled batches of consecutive-frame windows: (indices [B], prev [B]: position of the
    previous frame of the same window in the batch, or -1). ``max_frames``: stop after the
    windows that hold about that many frames (a random subset each epoch)."""
    wins = []
    for r in runs:
        off = int(torch.randint(0, window, (1,), generator=gen))  # shifts window boundaries
        wins += [r[max(st, 0) : st + window] for st in range(-off, r.size, window) if st + window > 0]
    perm = torch.randperm(len(wins), generator=gen).tolist()
    if max_frames is not None:
        sizes = np.cumsum([wins[i].size for i in perm])
        perm = perm[: int(np.searchsorted(sizes, max_frames)) + 1]
    batch, prev = [], []
    for i in perm:
        w = wins[i]
        base = len(batch)
        batch += w.tolist()
        prev += [-1] + list(range(base, base + w.size - 1))
        if len(batch) >= batch_size:
            yield np.asarray(batch), np.asarray(prev)
            batch, prev = [], []
    if batch:
        yield np.asarray(batch), np.asarray(prev)


def _loss(pred, gt, prev, scale: float, lam: float):  # [B,C,3],[B,C,3],[B] -> (total, mse, smooth)
    p, g = pred / scale, gt / scale
    mse = ((p - g) ** 2).sum(-1).mean()
    valid = prev >= 0
    if lam > 0 and bool(valid.any()):
        smooth = ((p[valid] - p[prev[valid]]) ** 2).sum(-1).mean()
    else:
        smooth = p.new_zeros(())
    return mse + lam * smooth, mse, smooth


def _optim_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for name, v in st.items():
            v = torch.as_tensor(v)
            tensors[f"optim/{idx}/{name}"] = v.reshape(1) if v.ndim == 0 else v
    return tensors, {"param_groups": sd["param_groups"]}


def _optim_from_tensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    template = opt.state_dict()
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        if not key.startswith("optim/"):
            continue
        _, idx, name = key.split("/", 2)
        state.setdefault(int(idx), {})[name] = v.reshape(()) if name == "step" else v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"] or template["param_groups"]})


def _write_metrics(run_dir: Path, history: list[dict]) -> None:
    with (run_dir / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
        w.writeheader()
        for row in history:
            w.writerow({k: row.get(k, "") for k in METRIC_FIELDS})


def _plot(run_dir: Path, history: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(ep, [r["train_loss"] for r in history], label="train")
    if any(not math.isnan(r["val_loss"]) for r in history):
        ax.plot(ep, [r["val_loss"] for r in history], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (MSE + lambda * smoothness, scaled units)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(run_dir / "loss_curve.png")
    plt.close(fig)


def train(
    frames: np.ndarray,  # [T, H, W] float32, per-channel normalised
    labels: np.ndarray,  # [T, C, 3] mm (C cage nodes, or N Gaussians for kind="direct")
    seq_ids: np.ndarray,  # [T] int, sequence of each frame
    times: np.ndarray,  # [T] float seconds
    *,
    config: TrainConfig,
    run_dir: str | Path,
    cage_dims: tuple[int, int, int] | None = None,  # for kind "gat" / "mlp"
    points: np.ndarray | None = None,  # [N, 3] canonical Gaussian centres, mm, for "direct"
    resume: bool = True,
    max_epochs: int | None = None,
    val_sequences: np.ndarray | None = None,
    checkpoint_extra: dict[str, Any] | None = None,
    on_epoch=None,
    bend_span_deg: np.ndarray | None = None,  # [T] each frame's bend direction (deg from u), NaN: not a bend
    taxel_uv: np.ndarray | None = None,  # [H, W, 2] taxel centres in the patch plane, mm
    body_axis_deg: np.ndarray | None = None,  # [T] each frame's body axis (deg from u), for model axis_input
) -> TrainResult:
    """Train a deformer; resumes from ``run_dir/last.*`` when present and ``resume``.

    ``max_epochs`` caps the epochs run by this call (time-sliced training; call again to go
    on); it is not part of the config, so resuming with another value is allowed.
    ``val_sequences``: the sequence ids to validate on (an explicit split) instead of the
    seeded ``val_fraction`` split. ``checkpoint_extra`` is stored in every checkpoint's JSON
    ``extra`` (e.g. the cage config a deformer stage needs). ``on_epoch(row)`` is called
    after every epoch with the metrics row (e.g. to log it elsewhere). ``bend_span_deg`` and
    ``taxel_uv`` feed ``config.narrow_body`` (the frames it may augment and where their taxels sit).
    ``body_axis_deg`` is the model's axis input when ``config.model["axis_input"]`` is true (the rig's
    clamp span direction: the axis its bends curve along and its twists turn about).
    """
    frames = np.asarray(frames, dtype=np.float32)
    labels = None if labels is None else np.asarray(labels, dtype=np.float32)
    seq_ids = np.asarray(seq_ids)
    times = np.asarray(times, dtype=np.float64)
    _check_data(frames, labels, seq_ids, times)
    span_all = uv_t = None
    if config.narrow_body > 0:
        if bend_span_deg is None or taxel_uv is None:
            raise TactoflowError("TrainConfig.narrow_body > 0 needs bend_span_deg [T] and taxel_uv [H, W, 2] "
                                 "(tactoflow train passes them); set narrow_body: 0 to train without it")
        span_all = torch.as_tensor(np.asarray(bend_span_deg, np.float32))
        uv_t = torch.as_tensor(np.asarray(taxel_uv, np.float32))
        if span_all.shape != (len(frames),) or uv_t.shape != (*frames.shape[1:], 2):
            raise TactoflowError(f"bend_span_deg {tuple(span_all.shape)} / taxel_uv {tuple(uv_t.shape)} do not match "
                                 f"the {len(frames)} frames of {frames.shape[1]}x{frames.shape[2]} taxels")
    a_in = None
    if config.model.get("axis_input", False):
        if body_axis_deg is None:
            raise TactoflowError("model axis_input needs body_axis_deg [T] (tactoflow train passes the rig's clamp "
                                 "orientation); set model.axis_input: false to train without it")
        a_in = torch.as_tensor(np.asarray(body_axis_deg, np.float32))
        if a_in.shape != (len(frames),) or not bool(torch.isfinite(a_in).all()):
            raise TactoflowError(f"body_axis_deg must be [{len(frames)}] finite degrees, one per frame; got "
                                 f"{tuple(a_in.shape)} with {int((~torch.isfinite(a_in)).sum())} non-finite")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if config.threads:
        torch.set_num_threads(config.threads)
    cfg_dict = dataclasses.asdict(config)
    cfg_dict.pop("progress")
    cfg_dict.pop("threads")
    cfg_dict.pop("compile")  # speed only, like threads: a run may resume with or without it

    if val_sequences is not None:
        va_seq = np.unique(np.asarray(val_sequences))
        tr_seq = np.setdiff1d(np.unique(seq_ids), va_seq)
        if tr_seq.size == 0:
            raise TactoflowError("every sequence is a validation sequence; give some training sequences")
    else:
        tr_seq, va_seq = split_by_sequence(seq_ids, config.val_fraction, config.seed)
    order = np.lexsort((times, seq_ids))
    tr_order = order[np.isin(seq_ids[order], tr_seq)]
    va_order = order[np.isin(seq_ids[order], va_seq)]
    tr_runs = _runs(tr_order, seq_ids[tr_order])
    va_runs = _runs(va_order, seq_ids[va_order])
    if config.val_frames is not None and va_runs:
        va_runs = _subsample_runs(va_runs, config.window, config.val_frames, config.seed)

    t_in = torch.from_numpy(time_input(times, seq_ids, config.time_mode, config.phase_period_s))
    x_all = torch.from_numpy(frames)
    y_all = torch.from_numpy(labels)
    tr_frames = x_all[tr_order]
    frame_mean = tr_frames.mean(0)
    frame_std = tr_frames.std(0).clamp_min(1e-6) if tr_frames.shape[0] > 1 else torch.ones_like(frame_mean)
    disp_scale = float(y_all[tr_order].pow(2).sum(-1).mean().sqrt().clamp_min(1e-6))

    kw = dict(config.model)
    kw.update(sensor_hw=tuple(frames.shape[1:]), time_mode=config.time_mode)
    if config.kind == "direct":
        if points is None or np.shape(points) != (labels.shape[1], 3):
            raise TactoflowError(
                f"kind='direct' needs points [N={labels.shape[1]}, 3] (canonical Gaussian centres, mm)"
            )
        kw["points"] = torch.as_tensor(np.asarray(points, dtype=np.float32))
    else:
        if cage_dims is None or math.prod(cage_dims) != labels.shape[1]:
            raise TactoflowError(
                f"cage_dims {cage_dims} do not match the labels' {labels.shape[1]} nodes; pass the "
                "cage grid the labels were computed on"
            )
        kw["cage_dims"] = tuple(cage_dims)

    torch.manual_seed(config.seed)
    model = build_model(config.kind, **kw)
    model.set_normalisation(frame_mean, frame_std, disp_scale)
    if config.kind == "gat":
        model.train_path = config.gat_path
    forward = _compiled_forward(model, config)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)

    history: list[dict] = []
    state = {"epoch": -1, "best_val": math.inf, "best_epoch": -1, "bad_epochs": 0, "stopped": False}
    last = run_dir / "last.safetensors"
    if resume and last.with_suffix(".json").is_file():
        m2, ck, extras = load_checkpoint(last, return_extra_tensors=True)
        saved_cfg = ck["extra"].get("train_config")
        if isinstance(saved_cfg, dict):  # a run saved before a key existed ran with its default
            defaults = json.loads(json.dumps(dataclasses.asdict(TrainConfig(kind=config.kind))))
            saved_cfg = {**{k: defaults[k] for k in cfg_dict if k not in saved_cfg and k in defaults}, **saved_cfg}
        if saved_cfg != json.loads(json.dumps(cfg_dict)):
            raise TactoflowError(
                f"{run_dir} holds a run with another training config; use a new --out directory "
                "or pass resume=False to start over"
            )
        model.load_state_dict(m2.state_dict())
        model.set_normalisation(m2.frame_mean, m2.frame_std, m2.disp_scale_mm)
        _optim_from_tensors(opt, extras, ck["extra"]["optimizer"])
        state = ck["extra"]["state"]
        history = ck["extra"]["history"]

    scale, lam = model.disp_scale_mm, config.smooth_lambda
    first = state["epoch"] + 1
    bar = tqdm(
        range(first, config.epochs), initial=first, total=config.epochs, desc=f"train {config.kind}",
        unit="epoch", disable=not config.progress or state["stopped"],
    )  # fmt: skip
    stop_at = config.epochs if max_epochs is None else min(config.epochs, first + max_epochs)
    for epoch in bar:
        if state["stopped"] or epoch >= stop_at:
            break
        t0 = time.perf_counter()
        lr = config.lr * 0.5 * (1.0 + math.cos(math.pi * epoch / config.epochs))  # cosine decay
        for g in opt.param_groups:
            g["lr"] = lr
        gen = torch.Generator().manual_seed(config.seed * 100_003 + epoch)
        model.train()
        sums = np.zeros(3)
        n = 0
        for idx, prev in _epoch_batches(tr_runs, config.window, config.batch_size, gen, config.frames_per_epoch):
            x = x_all[idx]
            if span_all is not None:
                x = _narrow_body(x, span_all[idx], uv_t, config, gen, prev)
            if config.noise_std > 0:
                x = x + config.noise_std * model.frame_std * torch.randn(x.shape, generator=gen)
            pred = forward(x, t_in[idx] if config.time_mode != "off" else None, None if a_in is None else a_in[idx])
            loss, mse, smooth = _loss(pred, y_all[idx], torch.from_numpy(prev), scale, lam)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sums += [loss.item() * len(idx), mse.item() * len(idx), smooth.item() * len(idx)]
            n += len(idx)
        tr = sums / max(n, 1)
        va = _evaluate(model, va_runs, x_all, y_all, t_in, config, scale, lam, a_in)
        row = {
            "epoch": epoch, "lr": lr, "train_loss": float(tr[0]), "train_mse": float(tr[1]),
            "train_smooth": float(tr[2]), "val_loss": float(va[0]), "val_mse": float(va[1]),
            "val_rmse_mm": float(va[2]), "best": 0, "seconds": time.perf_counter() - t0,
        }  # fmt: skip
        monitor = va[0] if va_runs else tr[0]
        if monitor < state["best_val"] - config.min_delta:
            state.update(best_val=float(monitor), best_epoch=epoch, bad_epochs=0)
            row["best"] = 1
            save_checkpoint(run_dir / "best", model,
                            extra={**(checkpoint_extra or {}), "epoch": epoch, "val_loss": float(monitor)})
        else:
            state["bad_epochs"] += 1
            if va_runs and state["bad_epochs"] >= config.patience:
                state["stopped"] = True
        state["epoch"] = epoch
        history.append(row)
        opt_tensors, opt_meta = _optim_to_tensors(opt)
        save_checkpoint(
            last, model, tensors=opt_tensors,
            extra={**(checkpoint_extra or {}), "state": state, "history": history, "optimizer": opt_meta,
                   "train_config": cfg_dict},
        )  # fmt: skip
        _write_metrics(run_dir, history)
        if epoch % 10 == 0:  # the plot costs ~0.2 s; it is redrawn at the end of the call too
            _plot(run_dir, history)
        bar.set_postfix(train=f"{tr[0]:.4g}", val=f"{va[0]:.4g}", rmse_mm=f"{va[2]:.3g}")
        if on_epoch is not None:
            on_epoch(row)
    bar.close()
    if history:
        _plot(run_dir, history)
    return TrainResult(
        best_checkpoint=run_dir / "best.safetensors",
        last_checkpoint=last,
        history=history,
        best_val_loss=state["best_val"],
        best_epoch=state["best_epoch"],
        stopped_early=bool(state["stopped"]),
    )


def _narrow_body(x: torch.Tensor, span: torch.Tensor, uv: torch.Tensor, config: TrainConfig,
                 gen: torch.Generator, prev: np.ndarray) -> torch.Tensor:
    """x [B, H, W] with a config.narrow_body share of its bend frames (span not NaN) read as if on a
    narrower body (tactoflow.learn.augment.narrow_body_factors). Width and side gain are drawn per
    window: a frame whose ``prev`` (its window's previous frame in the batch, -1: none) is set
    takes that frame's draws, as one body keeps its width."""
    B = x.shape[0]
    coin = torch.rand(B, generator=gen) < config.narrow_body
    (w_lo, w_hi), (s_lo, s_hi) = config.narrow_body_width_mm, config.narrow_body_side
    width = w_lo + (w_hi - w_lo) * torch.rand(B, generator=gen)
    side = s_lo + (s_hi - s_lo) * torch.rand(B, generator=gen)
    # a window's frames are consecutive in the batch and start where prev is -1: each frame
    # takes the draws of its window's first frame
    first = torch.from_numpy(np.maximum.accumulate(np.where(np.asarray(prev) < 0, np.arange(B), 0)))
    coin, width, side = coin[first], width[first], side[first]
    pick = coin & ~torch.isnan(span)
    if not bool(pick.any()):
        return x
    fac = narrow_body_factors(uv, span[pick], width[pick], side[pick])
    x = x.clone()
    x[pick] = x[pick] * fac
    return x


def _compiled_forward(model, config: TrainConfig):
    """The training forward: ``model`` itself, or its grid path under torch.compile (TrainConfig.compile)."""
    if not config.compile:
        return model
    if config.kind != "gat" or config.gat_path != "fast" or not getattr(model, "_is_grid", False):
        raise TactoflowError(
            "TrainConfig.compile needs kind: gat with gat_path: fast on a regular cage grid; "
            "set compile: false for other models"
        )
    if model.readout == "basis":
        raise TactoflowError(
            "TrainConfig.compile compiles the per-frame GAT path, which readout: basis does not use (its "
            "graph runs once per batch); set compile: false"
        )
    fn = compiled = torch.compile(model._forward_grid, dynamic=True)  # batches vary: windows end at sequence ends

    def forward(x, t=None, axis=None):
        nonlocal fn
        if fn is compiled:
            try:
                return compiled(x, t, axis)
            except Exception as e:  # no C++ compiler, an unsupported platform: train eagerly
                warnings.warn(f"torch.compile failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                              "training without it (set compile: false to silence this)", stacklevel=2)
                fn = model._forward_grid
        return fn(x, t, axis)

    return forward


def _subsample_runs(runs: list[np.ndarray], window: int, n_frames: int, seed: int) -> list[np.ndarray]:
    """A fixed, seeded choice of whole windows (``window`` consecutive frames) totalling about
    ``n_frames``, kept in time order: a cheaper validation set that still has consecutive pairs."""
    wins = [r[s : s + window] for r in runs for s in range(0, r.size, window)]
    perm = np.random.default_rng(seed).permutation(len(wins))
    sizes = np.cumsum([wins[i].size for i in perm])
    keep = np.sort(perm[: int(np.searchsorted(sizes, n_frames)) + 1])
    return [wins[i] for i in keep]


def _evaluate(model, runs, x_all, y_all, t_in, config: TrainConfig, scale: float, lam: float, a_in=None):
    """(loss, mse, node RMSE in mm) over validation sequences, in consecutive chunks."""
    if not runs:
        return (math.nan, math.nan, math.nan)
    model.eval()
    sums = np.zeros(3)
    n = 0
    with torch.no_grad():
        for r in runs:
            for s in range(0, r.size, config.batch_size):
                idx = r[s : s + config.batch_size]
                prev = torch.arange(-1, idx.size - 1)
                pred = model(x_all[idx], t_in[idx] if config.time_mode != "off" else None,
                             None if a_in is None else a_in[idx])
                loss, mse, _ = _loss(pred, y_all[idx], prev, scale, lam)
                sq_mm = float(((pred - y_all[idx]) ** 2).sum(-1).mean())
                sums += [float(loss) * idx.size, float(mse) * idx.size, sq_mm * idx.size]
                n += idx.size
    loss, mse, sq = sums / n
    return (loss, mse, math.sqrt(sq))
