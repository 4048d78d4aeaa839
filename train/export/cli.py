"""`cf-export`: a trained actor as a float32 ONNX model, and that model as C99 source.

    cf-export --checkpoint runs/NAME/best.pt --out runtime/assets/ddpg_default.onnx \\
              --model-card runtime/assets/MODEL_CARD.md --c-out runtime/assets/c
    cf-export --from-onnx old.onnx --out new.onnx       # re-export a model whose checkpoint is gone
    cf-export --target c --from-onnx model.onnx --out DIR   # only the C (cf_controller.h / .c / .sha256)

The procedure is ``train.export.pipeline``'s (on a candidate file beside ``--out``, so a
failed export never replaces the previous model); this module turns the command line into
its ``ExportRequest``.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from runtime.common.command_main import run_command
from train.export.graph import OPSET
from train.export.parity import ENGINES, PARITY_RANDOM_STATES, PARITY_TOL_MPS2
from train.export.pipeline import ExportError, ExportRequest, check_before_work, export, write_c


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cf-export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, default=None,
                     help="torch checkpoint holding {'actor': state_dict, ...} (e.g. runs/NAME/best.pt)")
    src.add_argument("--from-onnx", type=Path, default=None, metavar="MODEL.onnx",
                     help="an exported model: its initializers are the weights and its provenance metadata is kept "
                          "(re-export without the checkpoint); with --target c, the model to generate C from")
    p.add_argument("--target", choices=("onnx", "c"), default="onnx",
                   help="onnx (default): write the ONNX model to --out; c: write cf_controller.h, cf_controller.c and "
                        "their manifest cf_controller.sha256 (which ddpg-c requires) generated from --from-onnx into the "
                        "folder --out; a model whose metadata breaks the generator's grammars, or whose weights are in "
                        "an external file, is refused")
    p.add_argument("--out", required=True, type=Path, help="ONNX file to write (atomically), or the C folder")
    p.add_argument("--c-out", type=Path, default=None, metavar="DIR",
                   help="also write the C controller generated from the exported model into DIR (cf_controller.h, "
                        "cf_controller.c, cf_controller.sha256; none of them may be an input)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="training run folder with config.json, split.json, metrics CSV (default: the checkpoint's "
                        "folder)")
    p.add_argument("--events", type=Path, nargs="+", default=None,
                   help="event files for the parity check and the test-split metrics (default: the NGSIM files in "
                        "$CF_DATA_DIR or ./data/ngsim, if present)")
    p.add_argument("--split", type=Path, default=None,
                   help="split JSON for the test metrics (default: the run's split.json, else the shipped split)")
    p.add_argument("--metrics-json", type=Path, default=None,
                   help="test-split metrics to record instead of computing them (a JSON object of metric keys)")
    p.add_argument("--model-card", type=Path, default=None, help="also write a markdown model card here")
    p.add_argument("--placeholder", default=None,
                   help="mark the model card as a placeholder with this explanation (e.g. an untrained actor)")
    p.add_argument("--train-command", default=None, help="the cf-train command that produced the checkpoint, "
                   "for the card (default: from the run folder if recorded)")
    p.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset, >= 17 (default {OPSET})")
    p.add_argument("--random-states", type=int, default=PARITY_RANDOM_STATES,
                   help=f"random states in the parity check (default {PARITY_RANDOM_STATES})")
    p.add_argument("--parity-tol", type=float, default=PARITY_TOL_MPS2,
                   help="largest allowed max |engine - torch actor in float64| in m/s^2, in each installed engine of "
                        f"{', '.join(ENGINES)}; above it nothing is written (default {PARITY_TOL_MPS2}, the issue's "
                        "bound)")
    p.add_argument("--no-eval", action="store_true", help="skip the closed-loop test-split evaluation")
    return p


def request_from_args(args: argparse.Namespace, argv: list[str]) -> ExportRequest:
    """The ``ExportRequest`` of a parsed command line (``argv``: recorded on the model card)."""
    return ExportRequest(
        out=args.out, checkpoint=args.checkpoint, from_onnx=args.from_onnx, c_out=args.c_out, run_dir=args.run_dir,
        events=args.events, split=args.split, metrics_json=args.metrics_json, model_card=args.model_card,
        placeholder=args.placeholder, train_command=args.train_command, opset=args.opset,
        random_states=args.random_states, parity_tol=args.parity_tol, evaluate=not args.no_eval,
        command="cf-export " + shlex.join(argv))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    return run_command("cf-export", lambda: _main(args, argv), errors=(ExportError,))


def _main(args: argparse.Namespace, argv: list[str]) -> int:
    req = request_from_args(args, argv)
    check_before_work(req, args.target)
    if args.target == "c":
        if args.from_onnx is None:
            raise ExportError("--target c: give the model to generate from with --from-onnx MODEL.onnx")
        for path in write_c(args.from_onnx, args.out):
            print(f"wrote {path}")
        return 0
    summary = export(req)
    from train.export.card import CARD_KEYS, fmt

    par, tm = summary["parity"], summary["test_metrics"] or {}
    print(f"wrote {summary['out']} (sha256 {summary['model_sha256'][:16]}...)")
    for engine, diff in par["engines"].items():
        print(f"parity max |{engine} - torch float64| = {diff:.3g} m/s^2 over {par['states']} states "
              f"(tolerance {args.parity_tol})")
    print(f"max |onnxruntime - torch float32| = {par['vs_torch_float32_mps2']:.3g} m/s^2")
    if tm:
        print("test split: " + ", ".join(f"{k}={fmt(tm.get(k))}" for k in CARD_KEYS if k in tm))
    for path in summary["c_files"]:
        print(f"wrote {path}")
    print(f"done in {summary['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
