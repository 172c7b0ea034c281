"""``python -m trainer``: the FS6D-DPM trainer's command line.

Subcommands are registered in ``SUBCOMMANDS``: a list of ``(name, add_parser)`` entries, where ``add_parser(sub)``
adds its parser to argparse's sub-parser collection and sets ``func`` (the function that runs it and returns the
exit status). Adding ``eval`` or ``predict`` is writing one such function (here or in its own module) and appending
one entry.

Exit status (``generator.errors``, one table for both command lines): 0 done; 1 a path or input that cannot be read
or is invalid (a missing or corrupt checkpoint or dataset: ``CheckpointError``, ``ShardFormatError``); 2 a usage or
config value that is not allowed (argparse, ``--set``, ``--steps -5``, ``FitError``, a ``--set model.*`` that the
checkpoint's weights do not fit); 124 a deadline passed; 130 interrupted (after saving ``last.pt``). Every error the
project can name is one ``error: ...`` line (``main``); a traceback is a bug.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from generator.errors import EXIT_DEADLINE, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_USAGE
from trainer.config_show import add_config_parser

__all__ = ["SUBCOMMANDS", "add_fit_parser", "build_parser", "main"]

FIT_EPILOG = """\
examples:
  make render SHARDS=2 && python -m trainer fit --config tiny        # data/shapenet6d -> runs/tiny
  python -m trainer fit --data data/shapenet6d --out runs/a --config default --set train.batch_size=8
  python -m trainer fit --out runs/a --resume                         # continue runs/a from runs/a/last.pt
  python -m trainer fit --data other/ --out runs/ft --init runs/a/best.pt --set optim.lr=1e-4   # fine-tune
  torchrun --nproc_per_node 4 -m trainer fit --data data/shapenet6d --out runs/big --config paper
  python -m trainer fit --data data/bop/lm --out runs/lm-g0 --init runs/pretrain/best.pt --epochs 5 \\
      --set split.preset='"linemod"' --set split.test_group=0    # FS6D's fine-tuning on LineMOD groups 1, 2

writes RUN/config.json (resolved config), RUN/split.json, RUN/last.pt and RUN/best.pt (checkpoints: plain dicts
with config, model, optimiser, step, RNG states), RUN/metrics.jsonl and TensorBoard logs in RUN/tb
(tensorboard --logdir RUN/tb). Validation = match precision/recall on the split's held-out objects. On a BOP
folder fit reads one split (--split; default the protocol's training images: lm train, ycbv train_real) and never
trains on a held-out object; the paper fine-tunes for 5 epochs (--epochs 5 ends the schedule there).
"""


def _run_fit(args: argparse.Namespace) -> int:
    from trainer.config import ConfigError
    from trainer.fit import FitError, FitOptions, fit

    if args.steps is not None and args.steps < 0:
        print(f"error: --steps must be >= 0 (0: start up, validate and save last.pt without a training step), got "
              f"{args.steps}", file=sys.stderr)
        return EXIT_USAGE
    if args.epochs is not None and args.epochs < 1:
        print(f"error: --epochs must be >= 1, got {args.epochs}", file=sys.stderr)
        return EXIT_USAGE

    opts = FitOptions(out=args.out, data=args.data, config=args.config, overrides=args.overrides,
                      resume=args.resume, init=args.init, split=args.split, steps=args.steps, epochs=args.epochs,
                      device=args.device,
                      progress=args.progress)
    if args.resume and args.init is not None:
        print("error: --resume and --init exclude each other (resume continues a run; init starts one from weights)",
              file=sys.stderr)
        return 2
    if args.resume and args.config is not None:
        print("note: --resume uses the run's own config (RUN/last.pt); --config is ignored, --set still applies",
              file=sys.stderr)
    try:
        res = fit(opts)
    except (FitError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return exit_status(e) or EXIT_USAGE
    if res.interrupted:
        return 130
    if not res.is_main:
        return 0
    v = res.val or {}
    nan = float("nan")
    print(f"done: step {res.step}, val precision {v.get('precision', nan):.3f} recall {v.get('recall', nan):.3f} "
          f"(mutual-NN precision {v.get('precision_mnn', nan):.3f} recall {v.get('recall_mnn', nan):.3f}), "
          f"best.pt: train.best_metric {res.best_metric}, run {res.run_dir}")
    return 0


def add_fit_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fit",
        help="train FS6D-DPM on a dataset folder, validate on held-out objects",
        description="Train FS6D-DPM (few-shot 6D pose by dense RGB-D prototype matching) on few-shot episodes of a "
        "dataset folder: training objects from the config's split, validation on the held-out objects.",
        epilog=FIT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--data", type=str, default=None,
                   help="dataset folder or URL (s3://bucket/ds, ...: read through a local cache; default: "
                   "data/shapenet6d, the generator's default output; with --resume: the run's own)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<config name>)")
    p.add_argument("--config", default=None,
                   help="preset name (tiny, default, paper) or a JSON file (default: default)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set train.batch_size=8 --set model.cnn_widths=[16,32]; "
                   "repeatable")
    p.add_argument("--resume", action="store_true",
                   help="continue RUN from RUN/last.pt: weights, optimiser, LR schedule position, step, RNG states")
    p.add_argument("--init", type=Path, default=None, metavar="CKPT",
                   help="start from the weights of CKPT only (step 0, fresh optimiser): pretrain -> fine-tune")
    p.add_argument("--split", default=None, metavar="NAME",
                   help="BOP dataset folders: the split to train on (default: the protocol's training images, "
                   "train for LineMOD (lm), train_real for YCB-V (ycbv); a folder's only split otherwise)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="stop at global step N (default: optim.max_steps); the LR schedule still ends at "
                   "optim.max_steps, so set that for a short complete schedule")
    p.add_argument("--epochs", type=int, default=None, metavar="E",
                   help="end the LR schedule and training after E epochs of the training episodes (sets "
                   "optim.max_steps; FS6D fine-tunes on the benchmark for 5)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto: CUDA when available (with autocast, train.amp), else the CPU")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--progress", dest="progress", action="store_true", default=None, help="always show a progress bar")
    g.add_argument("--quiet", dest="progress", action="store_false", help="no progress bar (as every --quiet)")
    p.set_defaults(func=_run_fit)


def _add_eval(sub: argparse._SubParsersAction) -> None:
    from trainer.eval.cli import add_eval_parser

    add_eval_parser(sub)


def _add_predict(sub: argparse._SubParsersAction) -> None:
    from trainer.eval.predict import add_predict_parser

    add_predict_parser(sub)


#: (name, add_parser) of every subcommand, in --help order.
SUBCOMMANDS: list[tuple[str, Callable[[argparse._SubParsersAction], None]]] = [
    ("fit", add_fit_parser),
    ("eval", _add_eval),
    ("predict", _add_predict),
    ("config", add_config_parser),
]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m trainer",
        description="FS6D-DPM trainer: few-shot 6D pose estimation of novel objects by dense RGB-D prototype matching "
        "(He et al., CVPR 2022), trained on ShapeNet6D shards written by `python -m generator render`.",
        epilog="run `python -m trainer COMMAND --help` for a command's options.",
    )
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for _name, add in SUBCOMMANDS:
        add(sub)
    return ap


def exit_status(e: BaseException) -> int | None:
    """The exit status of an error the project names (``generator.errors``' table), None for anything else (a bug:
    its traceback is shown)."""
    from generator.errors import UsageError, UserError
    from generator.shards import ShardFormatError
    from trainer import fit_data
    from trainer.checkpoint import CheckpointError, WeightsMismatchError
    from trainer.config import ConfigError

    fit_input = getattr(fit_data, "FitInputError", None)  # a missing or unreadable dataset (a FitError)
    if fit_input is not None and isinstance(e, fit_input):
        return EXIT_INPUT
    if isinstance(e, WeightsMismatchError | ConfigError | UsageError | fit_data.FitError):
        return EXIT_USAGE
    if isinstance(e, CheckpointError | ShardFormatError | UserError):
        return EXIT_INPUT
    if isinstance(e, TimeoutError):
        return EXIT_DEADLINE
    if isinstance(e, OSError):
        return EXIT_INPUT
    try:
        from trainer.eval.settings import EvalError
    except ImportError:  # pragma: no cover
        return None
    return EXIT_USAGE if isinstance(e, EvalError) else None


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if getattr(args, "func", None) is None:
        ap.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `... | head`: the reader has what it wanted
        from generator.errors import stdout_closed

        return stdout_closed()
    except Exception as e:
        code = exit_status(e)
        if code is None:
            raise
        from trainer.config import ConfigError

        where = f"{e.filename}: " if isinstance(e, OSError) and getattr(e, "filename", None) else ""
        text = (e.strerror if isinstance(e, OSError) and e.strerror else str(e).strip()) or type(e).__name__
        print(f"error: {'config: ' if isinstance(e, ConfigError) else ''}{where}{text}", file=sys.stderr)
        return code
