"""Export a trained DCL-Net checkpoint into a serving artefact folder.

Usage:
    python -m dclpose.export.cli --checkpoint runs/demo/best.pt --models data/demo/models --out artifacts/demo
    python -m dclpose.export.cli --checkpoint runs/demo/best.pt --models data/demo/models --out artifacts/demo \\
        --int8 largest --calib-data data/demo --calib-split val --overwrite

Writes into --out: object_encoder.onnx, pose.onnx (refinement inside, dynamic batch),
features/obj_XXXXXX.npz (one per object of --models, built with the exported encoder),
manifest.json (config, opset, N_X, N_Y, grid, sha256 of every file, package versions, git commit,
onnxruntime-vs-torch parity), and pose_int8.onnx with --int8. Exits with status 1 (writing
nothing) when parity fails, unless --allow-parity-failure.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from dclpose.core.cli import parser_from_doc
from dclpose.export.graphs import DEFAULT_OPSET
from dclpose.export.parity import ParityError


def main(argv: list[str] | None = None) -> int:
    ap = parser_from_doc("python -m dclpose.export.cli", __doc__)
    ap.add_argument("--checkpoint", type=Path, required=True, help="model.train checkpoint (.pt)")
    ap.add_argument(
        "--models", type=Path, required=True, help="BOP models folder (models_info.json + obj_XXXXXX.ply, mm)"
    )
    ap.add_argument("--out", type=Path, required=True, help="artefact folder to create")
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    ap.add_argument(
        "--objects",
        type=int,
        nargs="*",
        default=None,
        metavar="ID",
        help="object ids to cache (default: all of models_info.json)",
    )
    ap.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset (default {DEFAULT_OPSET})")
    ap.add_argument("--static-batch", action="store_true", help="fix pose.onnx's batch axis to 1 (default: dynamic)")
    ap.add_argument("--seed", type=int, default=0, help="model point sampling seed (default 0, as in training)")
    ap.add_argument("--name", default=None, help="model name in model_version (default: the preset)")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    ap.add_argument(
        "--parity-batches",
        type=int,
        nargs="+",
        default=[1, 8],
        metavar="B",
        help="batch sizes of the parity check (default 1 8)",
    )
    ap.add_argument(
        "--allow-parity-failure",
        action="store_true",
        help="write the folder even if parity fails (recorded in manifest extra.parity)",
    )
    ap.add_argument(
        "--int8",
        choices=("none", "full", "largest"),
        default="none",
        help="also write pose_int8.onnx: full QDQ or only the largest MatMul/Gemm/Conv nodes",
    )
    ap.add_argument("--int8-coverage", type=float, default=0.8, help="FLOP fraction for --int8 largest (default 0.8)")
    ap.add_argument(
        "--calib-data", type=Path, default=None, help="BOP dataset root for int8 calibration (default: synthetic views)"
    )
    ap.add_argument("--calib-split", default="val", help="split of --calib-data (default val)")
    ap.add_argument("--calib-samples", type=int, default=64, help="calibration samples (default 64)")
    ap.add_argument(
        "--refine-iters",
        type=int,
        default=None,
        metavar="K",
        help="DCL-Net refinement iterations in pose.onnx, 0 up to the trained number (default: the trained number)",
    )
    ap.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    args = ap.parse_args(argv)

    # Progress from this package only: onnxscript's optimiser logs every rewrite at INFO.
    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stdout)
    logging.getLogger("export").setLevel(logging.WARNING if args.quiet else logging.INFO)
    import torch  # after argparse: --help stays fast

    from dclpose.export.pipeline import export_artifacts

    torch.set_num_threads(max(1, args.threads))
    try:
        manifest = export_artifacts(
            args.checkpoint,
            args.models,
            args.out,
            opset=args.opset,
            pose_batch_dynamic=not args.static_batch,
            sampling_seed=args.seed,
            obj_ids=args.objects,
            name=args.name,
            threads=args.threads,
            parity_batches=args.parity_batches,
            strict_parity=not args.allow_parity_failure,
            int8=None if args.int8 == "none" else args.int8,
            int8_coverage=args.int8_coverage,
            calibration_data=(args.calib_data, args.calib_split) if args.calib_data else None,
            calibration_samples=args.calib_samples,
            overwrite=args.overwrite,
            refine_iters=args.refine_iters,
        )
    except ParityError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"{manifest.model_version}: {len(manifest.objects)} objects, graphs {sorted(manifest.files)} in {manifest.root}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
