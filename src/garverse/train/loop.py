"""The generic training loop of the learned estimators: seeded Adam steps over a map-style
dataset, periodic validation and checkpoints, a loss curve and a manifest.

:func:`train` writes into ``out_dir`` (every file atomically; ``manifest.json`` last, so its
presence marks a finished run):

=============================  ===============================================================
``<name>.safetensors``         final weights + model config + metadata (``garverse.io.checkpoint``)
``resume.safetensors``         every ``checkpoint_every`` steps: weights and Adam state at that
                               step (``model.*`` / ``optimizer.*`` tensors); :func:`train` with
                               ``resume=True`` continues from it
``loss_curve.png``             train and validation loss against the step (log scale)
``manifest.json``              the resolved :class:`TrainConfig`, the model config, inputs,
                               history (logged losses, validation losses and metrics), outputs
=============================  ===============================================================

Determinism: :func:`seed_everything` seeds Python, numpy and torch; the sample order is a
concatenation of seeded permutations (``(seed, epoch)``) cut into batches, and a dataset with a
``set_epoch(epoch)`` method is told the epoch before its samples are drawn (seeded augmentation),
so a resumed run draws the same batches as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Mapping, Sequence

import numpy as np
import torch

from garverse.core.compute import ComputeConfig
from garverse.io.atomic import atomic_path
from garverse.io.checkpoint import checkpoint_path, load_checkpoint, save_checkpoint
from garverse.io.config_dict import dataclass_to_dict
from garverse.io.manifest import new_manifest, write_manifest

log = logging.getLogger(__name__)

#: File names of a training directory.
RESUME_NAME = "resume"
LOSS_CURVE = "loss_curve.png"
MANIFEST = "manifest.json"

#: ``loss_fn(model, batch) -> scalar tensor``; the batch is the collated dict of samples.
LossFn = Callable[[torch.nn.Module, Any], torch.Tensor]
#: ``metrics_fn(model, val_dataset) -> {name: float}``, run with the model in eval mode, no grad.
MetricsFn = Callable[[torch.nn.Module, Any], Mapping[str, float]]


@dataclass(frozen=True)
class LrSchedule:
    """Learning-rate factor against the step: linear warm-up from 0, then constant or a cosine
    decay to ``final_factor`` at the last step."""

    kind: Literal["constant", "cosine"] = "cosine"
    warmup_steps: int = 0
    final_factor: float = 0.05
    """Cosine only: the factor reached at the last step."""

    def __post_init__(self) -> None:
        if self.warmup_steps < 0 or not 0.0 <= self.final_factor <= 1.0:
            raise ValueError("warmup_steps must be >= 0 and final_factor in [0, 1]")

    def factor(self, step: int, total_steps: int) -> float:
        """Factor of the base rate at 0-based ``step`` of ``total_steps``."""
        if step < self.warmup_steps:
            return (step + 1) / (self.warmup_steps + 1)
        if self.kind == "constant":
            return 1.0
        span = max(total_steps - 1 - self.warmup_steps, 1)
        t = min(max(step - self.warmup_steps, 0) / span, 1.0)
        return self.final_factor + (1.0 - self.final_factor) * 0.5 * (1.0 + math.cos(math.pi * t))


@dataclass(frozen=True)
class TrainConfig:
    """One training run of the generic loop. Defaults run on a 2-core CPU."""

    steps: int = 2000
    """Optimiser steps."""
    batch_size: int = 16
    learning_rate: float = 1e-3
    """Adam base rate (the paper trains its coarse estimator at 3e-4, batch 128, for 1000 epochs of
    10,000 pairs; a CPU run takes far fewer steps, so a higher rate with a cosine decay)."""
    weight_decay: float = 0.0
    """Adam L2 weight decay."""
    grad_clip_norm: float | None = 10.0
    """Clip the gradients' global norm (None: no clipping)."""
    seed: int = 0
    log_every: int = 10
    """Steps between logged (averaged) training losses."""
    val_every: int = 200
    """Steps between validations (and at the last step)."""
    checkpoint_every: int = 500
    """Steps between ``resume.safetensors`` snapshots (and at the last step)."""
    schedule: LrSchedule = field(default_factory=LrSchedule)
    compute: ComputeConfig = field(default_factory=ComputeConfig)
    show_progress: bool = True
    """Show a tqdm progress bar (stderr)."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "val_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.learning_rate <= 0 or self.weight_decay < 0:
            raise ValueError("learning_rate must be > 0 and weight_decay >= 0")
        if self.grad_clip_norm is not None and self.grad_clip_norm <= 0:
            raise ValueError(f"grad_clip_norm must be > 0 or None, got {self.grad_clip_norm}")


#: Base of the presets.
BASE = TrainConfig()
#: A few steps: tests and a quick check that a pipeline runs.
SMOKE = dataclasses.replace(BASE, steps=3, batch_size=4, log_every=1, val_every=3, checkpoint_every=3,
                            schedule=LrSchedule("constant"), show_progress=False)
#: The shipped training run (docs/training.md: dataset size and time).
SHIP = dataclasses.replace(BASE, steps=10000, batch_size=16, log_every=50, val_every=1000, checkpoint_every=1000,
                           schedule=LrSchedule("cosine", warmup_steps=500))
TRAIN_PRESETS: dict[str, TrainConfig] = {"smoke": SMOKE, "ship": SHIP}


@dataclass(frozen=True, eq=False)
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        model: the trained model (eval mode), as saved in ``checkpoint``.
        checkpoint: the final ``<name>.safetensors``.
        steps: steps trained in total (resumed ones included).
        final_train_loss: mean training loss over the last ``log_every`` steps.
        final_val_loss: validation loss at the last step (None without a validation set).
        metrics: ``metrics_fn`` at the last step.
        history: the logged records (``{"step", "train_loss", "lr"}`` and ``{"step", "val_loss", ...}``).
        seconds_per_step: mean wall time of an optimiser step in this call (drawing the batch
            included; validation and checkpoints not).
    """

    model: torch.nn.Module
    checkpoint: Path
    steps: int
    final_train_loss: float
    final_val_loss: float | None
    metrics: Mapping[str, float]
    history: tuple[Mapping[str, float], ...]
    seconds_per_step: float


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators (call before building the model, so
    its initial weights follow the seed)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def batch_indices(num_samples: int, batch_size: int, seed: int, start_step: int = 0
                  ) -> Iterator[tuple[int, np.ndarray]]:
    """``(epoch, indices)`` of each batch from step ``start_step`` on: the concatenated seeded
    permutations of ``range(num_samples)`` (epoch e: ``default_rng([seed, e])``) cut into
    ``batch_size`` pieces (a batch may span two epochs and, for a tiny set, repeat samples); the
    epoch is that of the batch's first sample."""
    if num_samples < 1:
        raise ValueError("the training set is empty")
    pos = start_step * batch_size
    epoch, offset = divmod(pos, num_samples)
    perm = np.random.default_rng([seed, epoch]).permutation(num_samples)
    while True:
        batch, first_epoch = [], epoch
        while len(batch) < batch_size:
            take = perm[offset:offset + batch_size - len(batch)]
            batch.extend(take.tolist())
            offset += len(take)
            if offset == num_samples:
                epoch, offset = epoch + 1, 0
                perm = np.random.default_rng([seed, epoch]).permutation(num_samples)
        yield first_epoch, np.asarray(batch)


def _collate(samples: Sequence[Any]) -> Any:
    from torch.utils.data import default_collate

    return default_collate(list(samples))


def _to_device(batch: Any, device: str) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


def _draw(dataset: Any, epoch: int, indices: np.ndarray) -> Any:
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    return _collate([dataset[int(i)] for i in indices])


@torch.no_grad()
def evaluate_loss(model: torch.nn.Module, dataset: Any, loss_fn: LossFn, batch_size: int,
                  device: str = "cpu") -> float:
    """Sample-weighted mean of ``loss_fn`` over ``dataset`` in order (eval mode, no grad)."""
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    for start in range(0, len(dataset), batch_size):
        idx = range(start, min(start + batch_size, len(dataset)))
        batch = _to_device(_collate([dataset[i] for i in idx]), device)
        total += float(loss_fn(model, batch)) * len(idx)
        count += len(idx)
    model.train(was_training)
    return total / max(count, 1)


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Adam's state as flat tensors ``optimizer.<param>.<name>`` + the JSON rest."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for name, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optimizer.{pid}.{name}"] = v
            else:
                scalars[f"{pid}.{name}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _load_optimizer(opt: torch.optim.Optimizer, tensors: Mapping[str, torch.Tensor], meta: Mapping) -> None:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    for key, v in meta["scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


#: TrainConfig fields a resumed run may change (they do not change the optimisation up to the
#: resume step; a new ``steps`` stretches a cosine schedule from there on).
_RESUMABLE_CHANGES = ("steps", "log_every", "val_every", "checkpoint_every", "show_progress", "compute")


def _save_resume(out_dir: Path, model, opt, model_config, step: int, history: list, config: TrainConfig) -> None:
    opt_tensors, opt_meta = _optimizer_tensors(opt)
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()} | opt_tensors
    save_checkpoint(out_dir / RESUME_NAME, tensors, model_config,
                    {"step": step, "history": history, "optimizer": opt_meta,
                     "train_config": dataclass_to_dict(config)})


def _load_resume(out_dir: Path, model, opt, model_config, config: TrainConfig) -> tuple[int, list]:
    path = checkpoint_path(out_dir / RESUME_NAME)
    state, saved_model_config, meta = load_checkpoint(path, type(model_config))
    if saved_model_config != model_config:
        raise ValueError(f"{path}: saved for another model config; cannot resume")
    saved = dict(meta["train_config"])
    now = dataclass_to_dict(config)
    differs = sorted(k for k in now if k not in _RESUMABLE_CHANGES and saved.get(k) != now[k])
    if differs:
        raise ValueError(f"{path}: saved with another training config (differs in {differs}); cannot resume")
    model.load_state_dict({k[len("model."):]: v for k, v in state.items() if k.startswith("model.")})
    _load_optimizer(opt, {k: v for k, v in state.items() if k.startswith("optimizer.")}, meta["optimizer"])
    return int(meta["step"]), list(meta["history"])


def plot_loss_curve(path: str | os.PathLike, history: Sequence[Mapping[str, float]], title: str = "",
                    loss_label: str = "loss") -> None:
    """Write the train / validation loss curves of ``history`` as a PNG (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    ax = fig.add_subplot()
    for key, style in (("train_loss", "-"), ("val_loss", "o-")):
        pts = [(h["step"], h[key]) for h in history if key in h]
        if pts:
            ax.plot(*zip(*pts), style, label=key.replace("_", " "), markersize=3)
    ax.set_xlabel("step")
    ax.set_ylabel(loss_label)
    if any(h.get("train_loss", 0) > 0 for h in history):
        ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def check_out_dir(out_dir: str | os.PathLike, resume: bool) -> None:
    """``ValueError`` unless ``out_dir`` is absent or empty (a new run) or, with ``resume``, holds a
    ``resume.safetensors`` (also refused: a path that is a file)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} is a file, not a directory")
    if resume:
        if not checkpoint_path(out_dir / RESUME_NAME).is_file():
            raise ValueError(f"{out_dir}: nothing to resume (no {RESUME_NAME}.safetensors)")
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise ValueError(f"{out_dir} is not empty (resume to continue its run, or choose another directory)")


def train(model: torch.nn.Module, train_dataset: Any, val_dataset: Any | None, loss_fn: LossFn,
          config: TrainConfig, out_dir: str | os.PathLike, model_config: Any, *,
          metrics_fn: MetricsFn | None = None, metadata: Mapping[str, Any] | None = None,
          manifest_extra: Mapping[str, Any] | None = None, name: str = "model", loss_label: str = "loss",
          resume: bool = False) -> TrainResult:
    """Train ``model`` with Adam on ``train_dataset`` (map-style: ``len`` and ``[i]`` -> a sample
    that ``default_collate`` batches) for ``config.steps`` steps; validate on ``val_dataset``.

    Writes ``out_dir`` (module docstring). ``model_config`` is the dataclass that rebuilds the
    model (saved in the checkpoints); ``metadata`` (the training command, the data...) goes into
    the final checkpoint's metadata with the seed, steps, final losses and metrics;
    ``manifest_extra`` into the manifest; ``loss_label`` names the loss curve's axis.
    ``resume``: continue from ``out_dir``'s ``resume.safetensors`` (same model config; same
    training config but steps, logging, validation and snapshot intervals, progress and
    compute). Without ``resume``, ``out_dir`` must not hold a run already.

    Seeds with :func:`seed_everything` ``(config.seed)`` on entry (the caller seeds before
    building the model). Threads are the entry point's business (``core.compute``).
    """
    out_dir = Path(out_dir)
    device = config.compute.device
    check_out_dir(out_dir, resume)
    seed_everything(config.seed)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    start, history = 0, []
    if resume:
        start, history = _load_resume(out_dir, model, opt, model_config, config)
        log.info("resuming %s at step %d", out_dir, start)
        if start >= config.steps:
            raise ValueError(f"{out_dir}: already trained {start} steps (>= {config.steps})")
        (out_dir / MANIFEST).unlink(missing_ok=True)  # the run is unfinished again
    out_dir.mkdir(parents=True, exist_ok=True)

    from tqdm import tqdm

    model.train()
    stream = batch_indices(len(train_dataset), config.batch_size, config.seed, start)
    recent: list[float] = []
    val_loss, metrics, last_train = None, {}, float("nan")
    step_seconds = 0.0
    bar = tqdm(total=config.steps, initial=start, desc=name, unit="step", disable=not config.show_progress)
    try:
        for step in range(start, config.steps):
            t0 = time.perf_counter()
            lr = config.learning_rate * config.schedule.factor(step, config.steps)
            for group in opt.param_groups:
                group["lr"] = lr
            epoch, idx = next(stream)
            batch = _to_device(_draw(train_dataset, epoch, idx), device)
            loss = loss_fn(model, batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"step {step}: loss is {float(loss)}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
            opt.step()
            step_seconds += time.perf_counter() - t0
            recent.append(float(loss.detach()))
            done = step + 1
            is_last = done == config.steps
            bar.update(1)
            if done % config.log_every == 0 or is_last:
                rec = {"step": done, "train_loss": float(np.mean(recent)), "lr": lr}
                history.append(rec)
                bar.set_postfix(loss=f"{rec['train_loss']:.4g}")
                log.debug("step %d: train loss %.5g (lr %.3g)", done, rec["train_loss"], lr)
                last_train, recent = rec["train_loss"], []
            if val_dataset is not None and len(val_dataset) and (done % config.val_every == 0 or is_last):
                val_loss = evaluate_loss(model, val_dataset, loss_fn, config.batch_size, device)
                rec = {"step": done, "val_loss": val_loss}
                if metrics_fn is not None:
                    was_training = model.training
                    model.eval()
                    with torch.no_grad():
                        metrics = {k: float(v) for k, v in metrics_fn(model, val_dataset).items()}
                    model.train(was_training)
                    rec.update(metrics)
                history.append(rec)
                log.info("step %d: val loss %.5g %s", done, val_loss,
                         " ".join(f"{k}={v:.4g}" for k, v in metrics.items()))
            if done % config.checkpoint_every == 0 or is_last:
                _save_resume(out_dir, model, opt, model_config, done, history, config)
    finally:
        bar.close()
    trained = config.steps - start
    seconds_per_step = step_seconds / max(trained, 1)
    model.eval()
    meta = {**dict(metadata or {}), "seed": config.seed, "steps": config.steps,
            "final_train_loss": last_train, "final_val_loss": val_loss, "metrics": metrics,
            "train_config": dataclass_to_dict(config)}
    ckpt = save_checkpoint(out_dir / name, model.state_dict(), model_config, meta)
    plot_loss_curve(out_dir / LOSS_CURVE, history, title=name, loss_label=loss_label)
    manifest = new_manifest("train", config, model_config=dataclass_to_dict(model_config),
                            **dict(manifest_extra or {}), history=history,
                            result={"final_train_loss": last_train, "final_val_loss": val_loss,
                                    "metrics": metrics, "seconds_per_step": seconds_per_step})
    manifest["items"] = {name: {"checkpoint": ckpt.name}, "loss_curve": {"png": LOSS_CURVE},
                         "resume": {"checkpoint": checkpoint_path(RESUME_NAME).name}}
    write_manifest(out_dir / MANIFEST, manifest)
    log.info("trained %d steps (%.3f s/step): train loss %.5g, val loss %s -> %s", trained, seconds_per_step,
             last_train, "n/a" if val_loss is None else f"{val_loss:.5g}", ckpt)
    return TrainResult(model, ckpt, config.steps, last_train, val_loss, metrics, tuple(history), seconds_per_step)
