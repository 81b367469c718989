"""Command line: ``python -m diffgrasp_core <command>`` (also installed as ``diffgrasp``)."""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from .body.model import BodyModelError
from .checkpoint import CheckpointError
from .data.clips import DataError
from .geometry import GeometryError

REPO = Path(__file__).resolve().parents[1]


def _cmd_demo(args) -> int:
    """The README's main job (until a trained model is bundled): load the free body, render it."""
    return _cmd_body_picture(args)


def _cmd_body_picture(args) -> int:
    from .body.model import load_body_model
    from .viz import render_body_sheet

    t = time.time()
    model = load_body_model(args.body, gender=args.gender)
    print(f"loaded {model.data_path} ({model.num_vertices} vertices) in {time.time() - t:.2f} s")
    betas = [float(b) for b in args.betas.split(",")] if args.betas else None
    if betas is not None and len(betas) != model.num_betas:
        betas = (betas + [0.0] * model.num_betas)[: model.num_betas]
    out = render_body_sheet(model, args.out, betas=betas)
    print(f"wrote {out}")
    return 0


def _cmd_build_body(args) -> int:
    try:
        from .body.free_body import write_free_body
        import anny  # noqa: F401
    except ImportError:
        print("error: building the free body needs the 'anny' package: pip install -e '.[dev]'", file=sys.stderr)
        return 2
    write_free_body(args.out, n_samples=args.samples, seed=args.seed)
    return 0


def _cmd_train(args) -> int:
    from .train import config_from_args, train

    train(config_from_args(args))
    return 0


def _cmd_fixture(args) -> int:
    from .data.fixture import write_fixture_dataset

    print(f"wrote {write_fixture_dataset(args.out, n_clips=args.clips, frames=args.frames)}")
    return 0


def _cmd_synth(args) -> int:
    from .data.synth import synth

    objs = args.objects.split(",") if args.objects else None
    out = synth(args.out, args.clips, seed=args.seed, workers=args.workers, objects=objs, batch=args.batch)
    import json

    m = json.loads((out / "manifest.json").read_text())
    print(f"{m['clips']} clips kept of {m['attempts']} attempts ({m['windows_30_stride_15']} windows); "
          f"rejections: {m['reject_reasons']}; manifest in {out / 'manifest.json'}")
    return 0


def _cmd_prepare(args) -> int:
    from .data.external import prepare_arctic, prepare_grab

    fn = prepare_grab if args.dataset == "grab" else prepare_arctic
    out = fn(args.root, args.out, body_path=args.body, trust=args.trust_dataset)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffgrasp", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def body_opts(sp):
        sp.add_argument("--body", default=None,
                        help="SMPL-X folder or .npz (default: $DIFFGRASP_SMPLX_DIR, else the bundled free body)")
        sp.add_argument("--gender", default="neutral", help="neutral, male or female (real SMPL-X only)")
        sp.add_argument("--betas", default=None, help="comma-separated shape coefficients, e.g. 1.5,0,-1")

    d = sub.add_parser("demo", help="the main job: render the bundled body posed (out/free_body.png)")
    body_opts(d)
    d.add_argument("--out", default=str(REPO / "out" / "free_body.png"))
    d.set_defaults(func=_cmd_demo)

    bp = sub.add_parser("body-picture", help="render a body in T-pose, a reach pose and fists")
    body_opts(bp)
    bp.add_argument("--out", default="free_body.png")
    bp.set_defaults(func=_cmd_body_picture)

    bb = sub.add_parser("build-body", help="rebuild the free SMPL-X-format body from anny (about a minute)")
    bb.add_argument("--out", default=str(REPO / "models" / "body" / "smplx" / "SMPLX_NEUTRAL.npz"))
    bb.add_argument("--samples", type=int, default=256, help="phenotype samples for the shape PCA")
    bb.add_argument("--seed", type=int, default=0)
    bb.set_defaults(func=_cmd_build_body)

    from .train import add_train_args

    tr = sub.add_parser("train", help="train a model (resumable; torchrun for several processes)")
    add_train_args(tr)
    tr.set_defaults(func=_cmd_train)

    sy = sub.add_parser("synth", help="generate synthetic grasp clips (resumable, parallel)")
    sy.add_argument("--out", required=True)
    sy.add_argument("--clips", type=int, required=True, help="clip attempts (the quality gate keeps most)")
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    sy.add_argument("--batch", type=int, default=8, help="clips solved together by one IK call")
    sy.add_argument("--objects", default=None, help="comma-separated catalogue ids (default: all)")
    sy.set_defaults(func=_cmd_synth)

    pr = sub.add_parser("prepare", help="convert your own GRAB or ARCTIC copy to training clips")
    pr.add_argument("dataset", choices=["grab", "arctic"])
    pr.add_argument("--root", required=True, help="the dataset folder you downloaded")
    pr.add_argument("--out", required=True)
    pr.add_argument("--body", default=None, help="folder with the real SMPL-X files (the subjects' templates need them)")
    pr.add_argument("--trust-dataset", action="store_true",
                    help="allow unpickling the dataset's files (only under --root)")
    pr.set_defaults(func=_cmd_prepare)

    fx = sub.add_parser("make-fixture", help="write the tiny test dataset (a body carrying a box)")
    fx.add_argument("--out", required=True)
    fx.add_argument("--clips", type=int, default=4)
    fx.add_argument("--frames", type=int, default=40)
    fx.set_defaults(func=_cmd_fixture)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (BodyModelError, CheckpointError, DataError, GeometryError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
