"""``garverse train <model>``: train a learned model (on a synthesis, ``garverse synth``, or on real labelled photos)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys

#: Presets of ``garverse train coarse`` (the keys of ``garverse.train.coarse.COARSE_PRESETS``,
#: spelled here so that building the parser does not import torch).
COARSE_PRESET_NAMES = ("smoke", "ship")
#: Presets of ``garverse train parser`` (``garverse.train.parser.PARSER_PRESETS``).
PARSER_PRESET_NAMES = ("smoke", "ship", "scratch")
#: Presets of ``garverse train normals`` (``garverse.train.normals.NORMAL_PRESETS``).
NORMAL_PRESET_NAMES = ("smoke", "ship")
#: Presets of ``garverse train boundary`` (``garverse.train.boundary.BOUNDARY_PRESETS``).
BOUNDARY_PRESET_NAMES = ("smoke", "ship")
#: Presets of ``garverse train implicit`` (``garverse.train.implicit.IMPLICIT_PRESETS``).
IMPLICIT_PRESET_NAMES = ("smoke", "ship")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("train", help="train a learned model (coarse estimator, garment parser, normal estimator)",
                              description=__doc__.splitlines()[0])
    models = p.add_subparsers(dest="model", required=True)
    _add_model(models, "coarse", "the coarse garment estimator (paper §4.1): image -> PCA coefficients of the garment",
               "the coarse garment estimator on the train split of a synthesis and validate it on the test split",
               "coarse_estimator.safetensors (weights, config and PCA models)",
               "synthesis directory (garverse synth --out), with renders and PCA", COARSE_PRESET_NAMES,
               "smoke: a few steps of a small network (checks); ship: the shipped estimator", run_coarse)
    g = _add_model(models, "parser", "the garment parser: photo -> per-pixel garment, skin, hair, footwear labels",
                   "the garment parser on the train split of real labelled photos (the CCP copy, shared/data/ccp) "
                   "and validate it on its val split", "garment_parser.safetensors",
                   "CCP directory (images/, labels/, labels.json, split.json)", PARSER_PRESET_NAMES,
                   "smoke: a few steps of a tiny network on a few photos (checks); ship: the shipped parser "
                   "(with the pose network's body-part maps); scratch: the same network from the photos alone",
                   run_parser)
    g.add_argument("--synthetic", default=None,
                   help="also train on the render views of this synthesis's train split (garverse synth --out)")
    g.add_argument("--init", default=None, help="start from this parser checkpoint's weights (fine-tuning)")
    g.add_argument("--lr", type=float, default=None, help="Adam base learning rate (overrides the preset)")
    g.add_argument("--cut-head-augment", action="store_true",
                   help="also train on photos cut off at the shoulders and with the face hidden "
                        "(garverse.train.parser.CUT_AND_HIDDEN)")
    g.add_argument("--pose-features", action="store_true",
                   help="add the MediaPipe pose network's body-part maps to the parser's encoder "
                        "(garverse.vision.pose_features; ParserConfig.pose_features)")
    g.add_argument("--input-size", default=None, metavar="HxW",
                   help="the network's input size, e.g. 384x256 (multiples of 32; overrides the preset's)")
    g.add_argument("--image-head", action="store_true",
                   help="add the image-level head: channel gating by the crop's global features and a "
                        "class-presence loss (EncNet; ParserConfig.image_head)")
    g = _add_model(models, "normals", "the garment normal estimator: image crop -> front and back garment normal maps",
                   "the garment normal estimator on the train split of a synthesis's render views and validate it on "
                   "the test split", "normal_estimator.safetensors",
                   "synthesis directory (garverse synth --out), with renders", NORMAL_PRESET_NAMES,
                   "smoke: a few steps of a tiny network (checks); ship: the run to ship", run_normals)
    _add_mirror_argument(g)
    g = _add_model(models, "boundary", "the geometry-aware boundary predictor: boundary-cylinder occupancies",
                   "the geometry-aware boundary predictor (paper §4.4) on the train split of a synthesis and "
                   "validate it on the test split", "boundary_predictor.safetensors",
                   "synthesis directory (garverse synth --out), with renders", BOUNDARY_PRESET_NAMES,
                   "smoke: a few steps of a tiny network (checks); ship: the run to ship", run_boundary)
    g.add_argument("--no-triplane", action="store_true",
                   help="the 2D-only ablation: pixel-aligned features only, no triplane of the coarse garment")
    g = _add_model(models, "implicit", "the pixel-aligned implicit fine surface: image crop + normals + posed coarse "
                   "garment -> occupancy", "the implicit fine surface on the train split of a synthesis and validate "
                   "it on the test split", "implicit_surface.safetensors",
                   "synthesis directory (garverse synth --out), with renders", IMPLICIT_PRESET_NAMES,
                   "smoke: a few steps of a tiny network (checks); ship: the run to ship", run_implicit)
    g.add_argument("--no-coarse-prior", action="store_true",
                   help="the ablation without the coarse prior: no signed offset of the posed coarse garment")
    g.add_argument("--no-normals", action="store_true", help="the ablation without the normal maps")
    g.add_argument("--normal-model", default=None,
                   help="normal estimator whose predicted maps the network trains and validates on: a checkpoint, "
                        "'shipped', or 'none' for the true maps only (default: the preset's; ship: shipped)")
    g.add_argument("--predicted-normals", type=float, default=None,
                   help="probability that a training sample reads the predicted normal maps rather than the true "
                        "ones (default: the preset's; ship: 1)")
    _add_mirror_argument(g)
    return p


def _add_mirror_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mirror", type=float, default=None, metavar="P",
                   help="probability that a training sample is mirrored left-right (normals' x negated; "
                        "default: the preset's; ship: 0, never)")


def _mirrored(presets: dict, args: argparse.Namespace) -> tuple[dict, list[str]]:
    """``presets`` with ``--mirror`` applied (ValueError out of range: exit 2), and the flag to record."""
    import dataclasses

    if args.mirror is None:
        return presets, []
    return ({k: dataclasses.replace(v, mirror_probability=args.mirror) for k, v in presets.items()},
            ["--mirror", str(args.mirror)])


def _add_model(models, name: str, help_: str, what: str, checkpoint: str, data_help: str,
               presets: tuple[str, ...], preset_help: str, run) -> argparse.ArgumentParser:
    """One ``garverse train <name>`` subcommand with the arguments every model has."""
    m = models.add_parser(name, help=help_, description=f"Train {what}. Writes DIR/{checkpoint}, DIR/loss_curve.png, "
                                                        "DIR/resume.safetensors and DIR/manifest.json (docs/training.md).")
    m.add_argument("--data", required=True, help=data_help)
    _add_run_arguments(m, presets, preset_help)
    m.set_defaults(run=run)
    return m


def _add_run_arguments(p: argparse.ArgumentParser, presets: tuple[str, ...], preset_help: str) -> None:
    """The arguments every ``garverse train <model>`` has: output, preset, steps, seed, resume, progress."""
    p.add_argument("--out", required=True, help="output directory (new or empty; with --resume, a run to continue)")
    p.add_argument("--preset", choices=presets, default="ship", help=preset_help)
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (overrides the preset)")
    p.add_argument("--seed", type=int, default=None, help="seed (overrides the preset's 0)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last snapshot")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run."""
    words = ["garverse", "train", args.model, "--data", str(args.data), "--out", str(args.out), "--preset", args.preset]
    for flag, value in (("--steps", args.steps), ("--seed", args.seed), ("--synthetic", getattr(args, "synthetic", None)),
                        ("--init", getattr(args, "init", None)), ("--lr", getattr(args, "lr", None))):
        if value is not None:
            words += [flag, str(value)]
    if getattr(args, "cut_head_augment", False):
        words.append("--cut-head-augment")
    if getattr(args, "pose_features", False):
        words.append("--pose-features")
    if getattr(args, "image_head", False):
        words.append("--image-head")
    if getattr(args, "input_size", None):
        words += ["--input-size", args.input_size]
    return shlex.join(words + (["--resume"] if args.resume else []))


def run_coarse(args: argparse.Namespace) -> int:
    from garverse.train.coarse import COARSE_PRESETS, train_coarse

    return _run(args, COARSE_PRESETS, train_coarse)


def _run(args: argparse.Namespace, presets, train_fn, **extra) -> int:
    """Run ``train_fn(data, out, config, command=, resume=, **extra)`` with the preset and the flags."""
    import dataclasses

    from garverse.core.compute import configure_threads

    config = presets[args.preset]
    config = dataclasses.replace(config, train=_with_overrides(config.train, args))
    configure_threads(config.train.compute.num_threads)
    return _report(train_fn(args.data, args.out, config, command=_command(args), resume=args.resume, **extra))


def _report(result) -> int:
    """Print a finished run's summary (JSON) and return the exit status."""
    print(json.dumps({"checkpoint": str(result.checkpoint), "steps": result.steps,
                      "final_train_loss": result.final_train_loss, "final_val_loss": result.final_val_loss,
                      "metrics": result.metrics, "seconds_per_step": round(result.seconds_per_step, 4)}, indent=2))
    return 0


def _with_overrides(train_config, args: argparse.Namespace):
    import dataclasses

    changes = {"show_progress": not args.no_progress}
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.seed is not None:
        changes["seed"] = args.seed
    if getattr(args, "lr", None) is not None:
        changes["learning_rate"] = args.lr
    return dataclasses.replace(train_config, **changes)


def run_parser(args: argparse.Namespace) -> int:
    import dataclasses

    from garverse.train.parser import CUT_AND_HIDDEN, PARSER_PRESETS, train_parser

    presets = PARSER_PRESETS
    if args.cut_head_augment:
        presets = {k: dataclasses.replace(v, augment=dataclasses.replace(
            v.augment, cut_head_prob=CUT_AND_HIDDEN.cut_head_prob, hide_face_prob=CUT_AND_HIDDEN.hide_face_prob))
            for k, v in presets.items()}
    if args.pose_features:
        presets = {k: dataclasses.replace(v, model=dataclasses.replace(v.model, pose_features=True))
                   for k, v in presets.items()}
    if args.image_head:
        presets = {k: dataclasses.replace(v, model=dataclasses.replace(v.model, image_head=True))
                   for k, v in presets.items()}
    if args.input_size:
        try:
            h, w = (int(t) for t in args.input_size.lower().split("x"))
        except ValueError:
            print(f"garverse train parser: --input-size {args.input_size}: give HxW, e.g. 384x256", file=sys.stderr)
            return 2
        try:
            presets = {k: dataclasses.replace(v, model=dataclasses.replace(v.model, input_height=h, input_width=w))
                       for k, v in presets.items()}
        except ValueError as exc:  # ParserConfig's own check (multiples of 32)
            print(f"garverse train parser: --input-size {args.input_size}: {exc}", file=sys.stderr)
            return 2
    return _run(args, presets, train_parser, synthetic=args.synthetic, init=args.init)


def run_normals(args: argparse.Namespace) -> int:
    from garverse.train.normals import NORMAL_PRESETS, train_normals

    presets, flags = _mirrored(NORMAL_PRESETS, args)
    return _run_ablation(args, presets, train_normals, flags) if flags else _run(args, presets, train_normals)


def run_implicit(args: argparse.Namespace) -> int:
    import dataclasses

    from garverse.train.implicit import IMPLICIT_PRESETS, train_implicit

    changes, inputs = {}, []
    if args.normal_model is not None:
        none = args.normal_model == "none"
        changes |= {"normal_model": None, "predicted_normals": 0.0} if none else {"normal_model": args.normal_model}
        inputs += ["--normal-model", args.normal_model]
    if args.predicted_normals is not None:
        changes["predicted_normals"] = args.predicted_normals
        inputs += ["--predicted-normals", str(args.predicted_normals)]
    presets = {k: dataclasses.replace(v, **changes) for k, v in IMPLICIT_PRESETS.items()}  # ValueError: exit 2
    presets, mirror = _mirrored(presets, args)
    inputs += mirror
    flags = [f for f, on in (("--no-coarse-prior", args.no_coarse_prior), ("--no-normals", args.no_normals)) if on]
    if args.no_coarse_prior or args.no_normals:
        presets = {k: dataclasses.replace(v, model=dataclasses.replace(
            v.model, use_coarse_prior=not args.no_coarse_prior, use_normals=not args.no_normals))
            for k, v in presets.items()}
    flags = inputs + flags
    if not flags:
        return _run(args, presets, train_implicit)
    return _run_ablation(args, presets, train_implicit, flags)


def run_boundary(args: argparse.Namespace) -> int:
    from garverse.train.boundary import BOUNDARY_PRESETS, train_boundary

    if not args.no_triplane:
        return _run(args, BOUNDARY_PRESETS, train_boundary)
    presets = {k: v.without_triplane() for k, v in BOUNDARY_PRESETS.items()}
    return _run_ablation(args, presets, train_boundary, ["--no-triplane"])


def _run_ablation(args: argparse.Namespace, presets, train_fn, flags: list[str]) -> int:
    """``_run`` with an ablation's presets, its flags recorded at the end of the training command."""

    def train_ablation(data, out, config, command, resume):
        return train_fn(data, out, config, command=command + " " + " ".join(flags), resume=resume)

    return _run(args, presets, train_ablation)
