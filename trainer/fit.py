"""``python -m trainer fit``: train FS6D-DPM on few-shot episodes, validate on validation objects, checkpoint.

Read ``fit`` top to bottom: resolve the config (a preset/file + ``--set``, or the run's own config on ``--resume``),
open the dataset and its object split, build the model and AdamW, restore a checkpoint (``--resume``: everything;
``--init``: weights only), then loop: learning rate from ``get_lr(step)`` (warmup + cosine, nanoGPT), forward under
autocast (CUDA), NLL of the ground-truth assignment, backward (GradScaler for fp16), clip, step; log every
``train.log_every`` steps, validate every ``train.eval_every`` steps on the validation objects (never the test
objects: ``trainer.data.splits``), write ``last.pt`` every
``train.ckpt_every`` steps and at the end, ``best.pt`` whenever the validation metric improves.

Run folder (``--out RUN``)::

    RUN/config.json     the resolved config (what ``--resume`` uses)
    RUN/split.json      the object split (training, validation and test objects)
    RUN/last.pt         the latest checkpoint (``trainer.checkpoint``), RUN/best.pt the best validation so far
    RUN/metrics.jsonl   one JSON line per log/validation event (also in TensorBoard, RUN/tb, when installed)

Data order: step s of a run is batch ``s mod E`` of epoch ``s // E`` (E = steps per epoch), an epoch being a seeded
permutation of the training episodes (``make_rng(seed, "fit-order", epoch)``) cut into ``batch_size * world``
slices, one ``batch_size`` part per rank. Episode content depends only on (seed, epoch, index)
(``trainer.data.batch``), so
a resumed run sees exactly the batches the uninterrupted run would have, and CPU runs are bit-for-bit repeatable.

Loaders: one ``DataLoader`` serves every training epoch (``train_batches``: workers start once and keep their frame
caches), validation has its own with persistent workers (``validation_loader``); episodes carry the backbone's
neighbourhoods, computed in the workers (``trainer.model.neighbours``).

Several GPUs: ``torchrun --nproc_per_node G -m trainer fit ...`` (DDP; ranks read disjoint slices of each epoch,
validation is split across ranks and all-reduced, only rank 0 writes). ``train.batch_size`` is per rank.

BOP dataset folders (``--data data/bop/lm``, FS6D's fine-tuning, §4.4: "fine-tuned on benchmark datasets for five
epochs"): one split is read (``--split``; default: the protocol's training images, ``train`` for LineMOD,
``train_real`` for YCB-V, ``trainer.data.bop.default_split``). Training episodes come from the training objects' images
of that split only -- checked before the first step (``check_training_objects``) and on every episode
(``trainer.data.episodes``) -- and validation episodes from held-out images of the training objects (``split.val_mode``
"images"), never an image of a test object, never from
the ``test`` split that ``trainer eval`` queries. BOP data has no UV pass, so no texture blending.

Validation metrics (``trainer.model.matching``): match precision and recall on a seeded sample of
``train.eval_episodes``
of the held-out episodes, drawn over all of them (``validation_indices``: every held-out shard or scene can be in it,
the same sample at every validation), no augmentation unless ``train.eval_augment``; a predicted match being correct
when it lies within the episode's correspondence radius of the ground truth after ground-truth alignment.
``precision`` / ``recall`` use the model's matches (mutual argmax with probability > ``model.match_threshold``);
``precision_mnn`` / ``recall_mnn`` every mutual argmax (threshold 0), which still says something while an early
model is too unsure to pass the threshold. ``best.pt`` follows ``train.best_metric`` (ties: lower validation loss;
a precision / recall / F1 from fewer predicted matches than validation episodes counts as 0, ``_metric_value``).
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from trainer.checkpoint import (
    CheckpointError,
    check_resumable,
    config_diff,
    format_diff,
    get_rng_state,
    load_checkpoint,
    load_weights,
    restore_training_state,
    save_checkpoint,
)
from trainer.config import (
    OptimConfig,
    TrainerConfig,
    apply_overrides,
    config_from_dict,
    load_config,
    save_config,
    saved_config,
)
from trainer.data.batch import (
    Episode,
    EpisodeDataset,
)
from trainer.fit_data import (
    Dist,
    FitError,
    all_reduce,
    check_training_objects,
    data_root_of,
    epoch_batches,
    init_distributed,
    open_datasets,
    resolve_data_split,
    train_batches,
    validation_indices,
    validation_loader,
)
from trainer.model.matching import MatchCounts
from trainer.model.net import FS6DModel, batch_match_counts, build_model, count_parameters, matching_loss

__all__ = ["DEFAULT_DATA", "FitError", "FitOptions", "FitResult", "check_training_objects", "epoch_batches", "evaluate",
           "fit", "get_lr", "validation_indices"]

DEFAULT_DATA = Path("data/shapenet6d")  # the generator's default output (generator.cli.DEFAULT_OUT)


@dataclass
class FitOptions:
    """The command line of ``fit`` (see ``trainer.cli``). ``steps``: stop at this global step (default:
    ``optim.max_steps``, the end of the LR schedule; the schedule itself does not change). ``epochs``: instead, set
    ``optim.max_steps`` (the schedule's end, and where training stops) to this many epochs of the training episodes
    (FS6D fine-tunes for 5, ``trainer.eval.paper.FINETUNE_EPOCHS``). ``data``: None = the checkpoint's dataset on
    ``--resume``, else ``DEFAULT_DATA``. ``progress``: None = a bar on a terminal only."""

    out: Path | None = None  # None: runs/<config name>
    data: Path | None = None
    config: str | None = None
    overrides: list[str] = field(default_factory=list)
    resume: bool = False
    init: Path | None = None
    split: str | None = None  # BOP folders: the split to train on (None: the protocol's training split)
    steps: int | None = None
    epochs: int | None = None
    device: str = "auto"
    progress: bool | None = None


@dataclass
class FitResult:
    step: int  # global step reached
    losses: list[float]  # training loss of every step this call ran (rank 0)
    val: dict[str, float] | None  # the last validation
    best_metric: float | None
    interrupted: bool
    run_dir: Path
    is_main: bool = True  # rank 0 (the process that wrote the run folder)


# ------------------------------------------------------------------------------------------------ pure helpers
def get_lr(step: int, o: OptimConfig) -> float:
    """Learning rate of optimiser step ``step`` (0-based): linear warmup to ``lr`` over ``warmup_steps``, cosine
    decay to ``min_lr`` at ``max_steps``, ``min_lr`` after (nanoGPT's ``get_lr``)."""
    if step < o.warmup_steps:
        return o.lr * (step + 1) / (o.warmup_steps + 1)
    if step >= o.max_steps:
        return o.min_lr
    ratio = (step - o.warmup_steps) / max(1, o.max_steps - o.warmup_steps)
    return o.min_lr + 0.5 * (1.0 + math.cos(math.pi * ratio)) * (o.lr - o.min_lr)


# ------------------------------------------------------------------------------------------------- distributed
# ------------------------------------------------------------------------------------------------------ inputs
def resolve_config(opts: FitOptions, run: Path | None) -> tuple[TrainerConfig, dict[str, Any] | None]:
    """The run's config and, on ``--resume``, its last checkpoint."""
    if opts.resume and run is not None:
        last = run / "last.pt"
        if not last.is_file():  # a missing input (exit 1), as every missing checkpoint
            raise CheckpointError(f"--resume: {last} does not exist (start the run without --resume first)")
        ckpt = check_resumable(load_checkpoint(last), last)
        data = saved_config(ckpt["config"]).to_dict()  # keys the run predates keep the value it ran with
        new = apply_overrides(data, opts.overrides)  # e.g. a longer schedule or another eval interval
        diff = config_diff(data, new)
        if diff:
            print(f"note: --resume: --set changes the run's config in {format_diff(diff)}", file=sys.stderr)
        return config_from_dict(new), ckpt
    cfg = load_config(opts.config or "default", opts.overrides)
    run = run if run is not None else Path("runs") / cfg.name
    if (run / "last.pt").exists():
        raise FitError(f"{run} already holds a run (last.pt): continue it with --resume, or choose another --out")
    return cfg, None


def note_missing_shards(root: Path, doing: str = "training on") -> list[int]:
    """Say (stderr) which shards below the count ``render --shards N`` recorded in ``dataset.json`` are not
    complete -- deleted, or still being rendered -- so that training on fewer shards is never silent; returns them.
    Nothing for a BOP folder or a dataset without a recorded count (the loaders report a folder they cannot read)."""
    from generator.shards import Dataset, ShardFormatError

    try:
        ds = Dataset(root)
        missing = ds.missing_shards()
    except ShardFormatError:
        return []
    if missing:
        n = ds.info["num_shards"]
        shown = ", ".join(map(str, missing[:10])) + (", ..." if len(missing) > 10 else "")
        print(f"note: {root}: {len(missing)} of the {n} shards that `render --shards {n}` recorded are not complete "
              f"(deleted, or still being rendered: {shown}); {doing} the {n - len(missing)} others. "
              f"`python -m generator verify {root}` lists them", file=sys.stderr)
    return missing


def amp_dtype(cfg: TrainerConfig, device: torch.device) -> torch.dtype | None:
    """Autocast dtype: None on the CPU or with ``train.amp = "off"``."""
    if device.type != "cuda" or cfg.train.amp == "off":
        return None
    if cfg.train.amp == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[cfg.train.amp]


def configure_optimizer(model: torch.nn.Module, o: OptimConfig, device: torch.device) -> torch.optim.AdamW:
    """AdamW; weight decay on >= 2-D tensors (weights, kernels) only, as nanoGPT."""
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [{"params": [p for p in params if p.dim() >= 2], "weight_decay": o.weight_decay},
              {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=o.lr, betas=(o.beta1, o.beta2), fused=device.type == "cuda")


class MetricsLog:
    """TensorBoard (RUN/tb, when ``tensorboard`` is installed) + RUN/metrics.jsonl; rank 0 only."""

    def __init__(self, run: Path, enabled: bool) -> None:
        self.enabled = enabled
        self.tb = None
        self.jsonl = None
        if not enabled:
            return
        self.jsonl = open(run / "metrics.jsonl", "a")  # closed in close()
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"))
        except ImportError:
            print("note: tensorboard is not installed; metrics go to metrics.jsonl only", file=sys.stderr)

    def log(self, step: int, kind: str, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(f"{kind}/{k}", v, step)
        self.jsonl.write(json.dumps({"step": step, "kind": kind, **values}) + "\n")
        self.jsonl.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.jsonl is not None:
            self.jsonl.close()


# ------------------------------------------------------------------------------------------------- validation
@torch.no_grad()
def evaluate(model: FS6DModel, ds: EpisodeDataset, cfg: TrainerConfig, d: Dist, dtype: torch.dtype | None,
             loader: DataLoader | None = None) -> dict[str, float]:
    """Loss and match precision/recall on ``train.eval_episodes`` held-out episodes, a seeded sample over all of
    them (``validation_indices``), split over ranks. ``loader``: ``validation_loader(ds, cfg, d)``, kept by the
    caller so that its workers persist across validations (None: a new one)."""
    was_training = model.training
    model.eval()
    loader = validation_loader(ds, cfg, d) if loader is None else loader
    counts, mnn, loss_sum, n = MatchCounts(), MatchCounts(), 0.0, 0
    for batch in loader:
        batch = batch.to(d.device)
        with torch.autocast(d.device.type, dtype=dtype, enabled=dtype is not None):
            out = model(batch)
            loss, gt = matching_loss(out, batch, cfg.model.match_loss_balance, cfg.model.unmatched_margin,
                                         cfg.model.match_positives)
        counts = counts + batch_match_counts(out, batch, gt)
        mnn = mnn + batch_match_counts(out, batch, gt, threshold=0.0)  # every mutual argmax, no probability threshold
        loss_sum += float(loss) * len(batch.obj_id)
        n += len(batch.obj_id)
    tot = all_reduce(torch.cat([counts.as_tensor(), mnn.as_tensor(), torch.tensor([loss_sum, n], dtype=torch.float64)])
                      .to(d.device), d).cpu()
    k = len(counts.as_tensor())
    counts, mnn = MatchCounts.from_tensor(tot[:k]), MatchCounts.from_tensor(tot[k:2 * k])
    model.train(was_training)
    return {"loss": float(tot[-2] / max(tot[-1], 1)), **counts.summary(), "precision_mnn": mnn.precision,
            "recall_mnn": mnn.recall, "predicted_mnn": mnn.predicted, "episodes": float(tot[-1])}


def _metric_value(metric: str, val: dict[str, float]) -> float:
    """``val[metric]`` as checkpoint selection reads it: a precision / recall / F1 from fewer predicted matches than
    validation episodes (at the model's threshold) counts as 0 -- with one match in 96 episodes a lucky hit made a
    half-trained checkpoint the best by F1 -- so such validations compete by loss alone."""
    if metric != "loss" and val.get("predicted", 0.0) < val.get("episodes", 1.0):
        return 0.0
    return val[metric]


def _better(metric: str, val: dict[str, float], best: tuple[float, float] | None) -> bool:
    """``val`` beats ``best = (metric, loss)``: lower loss for ``"loss"``, else a higher metric (``_metric_value``),
    ties broken by the lower loss (an untrained model predicts no match at all, so early F1s tie at 0)."""
    if best is None:
        return True
    if metric == "loss":
        return val["loss"] < best[1]
    v = _metric_value(metric, val)
    return v > best[0] or (v == best[0] and val["loss"] < best[1])


# -------------------------------------------------------------------------------------------------------- fit
def fit(opts: FitOptions) -> FitResult:
    """Train (see the module docstring). Raises ``FitError`` / ``ConfigError`` for bad inputs."""
    d = init_distributed(opts.device)
    if opts.out is None and opts.resume:
        raise FitError("--resume needs --out RUN (the run folder to continue)")
    cfg, ckpt = resolve_config(opts, Path(opts.out) if opts.out is not None else None)
    run = Path(opts.out) if opts.out is not None else Path("runs") / cfg.name
    if opts.steps is not None and opts.epochs is not None:
        raise FitError("--steps and --epochs exclude each other (--epochs sets optim.max_steps)")
    if opts.epochs is not None and opts.epochs < 1:
        raise FitError(f"--epochs must be >= 1, got {opts.epochs}")
    if opts.steps is not None and opts.steps < 0:
        raise FitError(f"--steps must be >= 0 (0: start up, validate and save, no training step), got {opts.steps}")
    data_root = data_root_of(opts.data if opts.data is not None else ckpt["data"] if ckpt else DEFAULT_DATA)
    if d.main:
        note_missing_shards(data_root)
    want_split = opts.split if opts.split is not None else (ckpt.get("data_split") if ckpt and opts.data is None
                                                            else None)
    data_split = resolve_data_split(data_root, want_split)
    train_ds, val_ds, split = open_datasets(data_root, cfg, data_split)
    per_epoch = len(epoch_batches(len(train_ds), cfg.train.batch_size, cfg.seed, 0, d.rank, d.world))
    if opts.epochs is not None:  # the schedule ends after this many epochs (recorded in config.json)
        cfg.optim.max_steps = int(opts.epochs) * per_epoch
        if cfg.optim.warmup_steps >= cfg.optim.max_steps and d.main:
            print(f"note: optim.warmup_steps {cfg.optim.warmup_steps} >= the {cfg.optim.max_steps} steps of "
                  f"{opts.epochs} epoch(s): the learning rate only warms up (set optim.warmup_steps lower)",
                  file=sys.stderr)
    max_steps = cfg.optim.max_steps if opts.steps is None else int(opts.steps)

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank (DDP broadcasts rank 0's anyway)
    if d.device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    model = build_model(cfg).to(d.device)
    optimizer = configure_optimizer(model, cfg.optim, d.device)
    dtype = amp_dtype(cfg, d.device)
    scaler = torch.amp.GradScaler(d.device.type, enabled=dtype == torch.float16)
    step, best, best_step = 0, None, None  # best = (best metric, its validation loss)
    if ckpt is not None:  # --resume: weights, optimiser, LR schedule position, scaler, RNGs
        step, best, best_step = restore_training_state(ckpt, run / "last.pt", model, optimizer, scaler, cfg)
    elif opts.init is not None:  # --init: weights only (pretrain -> fine-tune); step, optimiser, best start afresh
        load_weights(model, load_checkpoint(opts.init), opts.init, cfg, "this run's config (--config, --set)")
    raw_model = model
    if d.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[d.local_rank] if d.device.type == "cuda"
                                                          else None)

    if d.main:
        run.mkdir(parents=True, exist_ok=True)
        save_config(cfg, run / "config.json")
        (run / "split.json").write_text(json.dumps(split.to_dict()) + "\n")
        n_params = count_parameters(raw_model)["total"]
        print(f"fit: {cfg.name} config, {n_params / 1e6:.2f}M parameters, {len(train_ds)} training episodes, "
              f"{len(val_ds)} validation episodes, device {d.device}{f' x{d.world}' if d.world > 1 else ''}, amp "
              f"{dtype}, steps {step} -> {max_steps}", file=sys.stderr)
        vi = split.val_images
        print(f"fit: objects: train {list(split.train_obj_ids)}; validation "
              f"{'= held-out images (' + format(vi.fraction, 'g') + ') of the training objects' if vi else ''}"
              f"{'' if vi else list(split.val_obj_ids)}; test {list(split.test_obj_ids)} (never read by fit)",
              file=sys.stderr)
        if data_split is not None:
            from trainer.eval.paper import FINETUNE_EPOCHS

            print(f"fit: BOP folder {data_root}, split {data_split!r}: training on objects {list(split.train_obj_ids)}"
                  f" only (test objects {list(split.test_obj_ids)} are never read; validation on held-out "
                  f"{data_split!r} images of the training objects, never trained on); one epoch = {per_epoch} steps "
                  f"at batch size {cfg.train.batch_size}"
                  f"{f' x{d.world}' if d.world > 1 else ''}, the paper fine-tunes for {FINETUNE_EPOCHS} epochs = "
                  f"{FINETUNE_EPOCHS * per_epoch} steps (--epochs {FINETUNE_EPOCHS})", file=sys.stderr)
    log = MetricsLog(run, d.main)

    def checkpoint_state() -> dict[str, Any]:
        return {"config": cfg.to_dict(), "model": raw_model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": {"kind": "warmup_cosine", "step": step, "next_lr": get_lr(step, cfg.optim)},
                "scaler": scaler.state_dict() if scaler.is_enabled() else {}, "step": step,
                "best_metric": best and best[0], "best_loss": best and best[1], "best_step": best_step,
                "rng": get_rng_state(), "split": split.to_dict(), "data": str(data_root), "data_split": data_split,
                "world_size": d.world}

    def validate() -> dict[str, float]:
        nonlocal best, best_step
        val = evaluate(raw_model, val_ds, cfg, d, dtype, val_loader)
        improved = _better(cfg.train.best_metric, val, best)
        if improved:
            best, best_step = (_metric_value(cfg.train.best_metric, val), val["loss"]), step
        log.log(step, "val", val)
        if d.main:
            if improved:
                save_checkpoint(checkpoint_state(), run / "best.pt")
            tqdm.write(f"step {step}: val loss {val['loss']:.4f} precision {val['precision']:.3f} recall "
                       f"{val['recall']:.3f} f1 {val['f1']:.3f} | mutual-NN precision {val['precision_mnn']:.3f} "
                       f"recall {val['recall_mnn']:.3f} ({int(val['episodes'])} validation episodes)"
                       f"{' *best*' if improved else ''}", file=sys.stderr)
        return val

    from generator.progress import tqdm as progress_bar  # a bar on a terminal, else a line every 30 s

    bar = (tqdm if opts.progress else progress_bar)(total=max_steps, initial=step, disable=(not d.main) or (
        opts.progress is False), desc="fit", unit="step", dynamic_ncols=True)
    losses: list[float] = []
    pending: list[torch.Tensor] = []  # losses not yet copied to the host (one sync per log interval)
    val, last_val_step, interrupted = None, None, False
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt) if d.main and _is_main_thread() else None
    batches: Iterator[Episode] | None = None
    val_loader = validation_loader(val_ds, cfg, d)  # its workers start at the first validation and stay
    model.train()
    try:
        if step == 0 and cfg.train.eval_at_start and step < max_steps:
            val, last_val_step = validate(), step  # the untrained model's numbers, for the curves
        batches = train_batches(train_ds, cfg, step, d)
        t_log, step_log = time.perf_counter(), step
        while step < max_steps:
            batch = next(batches).to(d.device, non_blocking=True)
            lr = get_lr(step, cfg.optim)
            for g in optimizer.param_groups:
                g["lr"] = lr
            with torch.autocast(d.device.type, dtype=dtype, enabled=dtype is not None):
                out = model(batch)
                loss, gt = matching_loss(out, batch, cfg.model.match_loss_balance, cfg.model.unmatched_margin,
                                         cfg.model.match_positives)
            scaler.scale(loss).backward()
            if cfg.optim.grad_clip > 0:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(raw_model.parameters(), cfg.optim.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            pending.append(loss.detach())
            bar.update(1)

            if step % cfg.train.log_every == 0 or step == max_steps:
                new = torch.stack(pending).float().cpu().tolist()
                losses += new
                pending.clear()
                dt = time.perf_counter() - t_log
                eps = (step - step_log) * cfg.train.batch_size * d.world / max(dt, 1e-9)
                c = batch_match_counts(out, batch, gt)
                log.log(step, "train", {"loss": sum(new) / len(new), "lr": lr, "precision": c.precision,
                                        "recall": c.recall, "episodes_per_s": eps})
                bar.set_postfix(loss=f"{new[-1]:.4f}", ep_s=f"{eps:.1f}", lr=f"{lr:.2e}")
                if getattr(bar, "line_mode", False) and d.main:  # off a terminal: a line per log interval
                    bar.write(f"step {step}: loss {new[-1]:.4f} lr {lr:.2e} {eps:.1f} episodes/s", file=sys.stderr)
                t_log, step_log = time.perf_counter(), step
            if step % cfg.train.eval_every == 0:
                val, last_val_step = validate(), step
            if step % cfg.train.ckpt_every == 0 and d.main and step < max_steps:
                save_checkpoint(checkpoint_state(), run / "last.pt")
        if last_val_step != step:  # every run ends validated, so best.pt exists
            val, last_val_step = validate(), step
    except KeyboardInterrupt:
        interrupted = True
        if d.main:
            tqdm.write(f"interrupted at step {step}: saving {run / 'last.pt'}", file=sys.stderr)
    finally:
        if batches is not None:
            batches.close()  # shuts the loader's workers down
        val_loader = None  # and the validation loader's persistent ones
        losses += torch.stack(pending).float().cpu().tolist() if pending else []
        if d.main:
            save_checkpoint(checkpoint_state(), run / "last.pt")
        bar.close()
        log.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if d.world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()
    return FitResult(step=step, losses=losses, val=val, best_metric=best and best[0], interrupted=interrupted,
                     run_dir=run, is_main=d.main)


def _raise_interrupt(signum: int, frame: Any) -> None:  # SIGTERM (e.g. a scheduler's preemption) -> save and stop
    raise KeyboardInterrupt


def _is_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
