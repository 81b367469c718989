"""Command line: ``python -m diffgrasp_core <command>`` (also installed as ``diffgrasp``)."""
from __future__ import annotations

import argparse
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from .body.model import BodyModelError
from .checkpoint import CheckpointError
from .data.clips import DataError
from .train import TrainError
from .geometry import GeometryError
from .guidance import Cancelled
from .api import RequestError
from . import options
from .resources import CHECKOUT, shared

EXAMPLE = shared("examples", "mug")


def _cmd_demo(args) -> int:
    """The README's main job: a grasp for the bundled example (a mug lifted to the mouth) with the
    bundled model -> out/demo.npz, out/demo.gif (three views), out/demo.blend (when bpy is there)."""
    import importlib.util
    import subprocess

    import numpy as np

    from .api import GraspRequest, generate, get_body, read_motion_json
    from .data.clips import Clip
    from .viz import render_clip_gif

    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mot = read_motion_json(EXAMPLE / "MOTION.json")
    req = GraspRequest(fps=mot["fps"], keyframes=mot["keyframes"], mesh_path=str(EXAMPLE / "mug.ply"),
                       model=args.model, samples=args.samples, seed=args.seed)
    print(f"[demo] generating a grasp for {EXAMPLE / 'mug.ply'} ({len(mot['keyframes'])} keyframes at {mot['fps']} fps)")
    m = generate(req, progress=_Progress())
    npz = m.save(out / "demo.npz")
    print(f"[demo] wrote {npz} ({len(m.frames)} frames, {m.timings['total']:.1f} s)")
    for k, v in m.metrics.items():
        print(f"  {k:28s} {v:.4g}")
    import trimesh

    mesh = trimesh.load(EXAMPLE / "mug.ply", force="mesh", process=False)
    every = max(1, int(round(m.fps / 7.5)))
    P = m.object_poses
    clip = Clip("demo", "mug (YCB 025)", "free body", m.gender, m.betas, m.fps, m.trans.astype(np.float32),
                m.poses.reshape(-1, 55, 3).astype(np.float32), P[:, :3, :3], P[:, :3, 3], m.contact,
                extra={"table_h": float(P[0, 2, 3])})
    gif = render_clip_gif(get_body(None, "neutral"), clip, mesh, out / "demo.gif", every=every, views=(0.0, 75.0, -60.0))
    print(f"[demo] wrote {gif}")
    if importlib.util.find_spec("bpy") is None:
        print("[demo] bpy is not installed: skipping out/demo.blend (pip install bpy==5.0.1)")
        return 0
    r = subprocess.run([sys.executable, str(shared("blender_addon", "import_npz.py")), str(npz), "--object",
                        str(EXAMPLE / "mug.ply"), "--out", str(out / "demo.blend"), "--table"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        print(f"error: writing demo.blend failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}", file=sys.stderr)
        return 1
    print(f"[demo] wrote {out / 'demo.blend'} (open it in Blender 4.2+ and press play)")
    return 0


def _cmd_body_picture(args) -> int:
    from .body.model import load_body_model
    from .viz import render_body_sheet

    t = time.time()
    model = load_body_model(args.body, gender=args.gender)
    print(f"loaded {model.data_path} ({model.num_vertices} vertices) in {time.time() - t:.2f} s")
    betas = _parse_floats(args.betas, "--betas") if args.betas else None
    if betas is not None and len(betas) > model.num_betas:
        raise RequestError(f"--betas: the body has {model.num_betas} shape coefficients, got {len(betas)}")
    if betas is not None:
        betas = betas + [0.0] * (model.num_betas - len(betas))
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


class _Progress:
    """A one-line progress bar on a terminal (stderr), a line per 10% otherwise."""

    def __init__(self, enabled: bool = True):
        self.tty = sys.stderr.isatty()
        self.enabled = enabled
        self.t0 = time.time()
        self.last = -1

    def __call__(self, frac: float, stage: str) -> None:
        if not self.enabled:
            return
        el = time.time() - self.t0
        eta = el / frac * (1 - frac) if frac > 0.02 else float("nan")
        if self.tty:
            bar = "#" * int(frac * 30)
            sys.stderr.write(f"\r[{bar:<30}] {frac * 100:5.1f}% {stage:<22} {el:5.1f}s elapsed, ETA {eta:4.0f}s ")
            if frac >= 1:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif int(frac * 10) != self.last:
            self.last = int(frac * 10)
            print(f"[generate] {frac * 100:3.0f}% {stage} ({el:.1f}s)", file=sys.stderr, flush=True)


def _parse_floats(text, what: str, n: int | None = None) -> list[float]:
    from .api import RequestError

    try:
        vals = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise RequestError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise RequestError(f"{what}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


def _request_from_args(args):
    from .api import GraspRequest, read_motion_json

    mot = read_motion_json(args.motion)
    return GraspRequest(
        fps=mot["fps"], matrices=mot.get("matrices"), keyframes=mot.get("keyframes"),
        first_frame=int(mot.get("first_frame", 0)), mesh_path=args.object,
        betas=tuple(_parse_floats(args.betas, "--betas")) if getattr(args, "betas", None) else (),
        gender=getattr(args, "gender", "neutral"), body_model=getattr(args, "body_model", None),
        model=getattr(args, "model", None),
        start=tuple(_parse_floats(args.start, "--start", 3)) if getattr(args, "start", None) else None,
        method=getattr(args, "method", "diffgrasp"), **options.from_flags(args))


def _check_writable(out: Path) -> None:
    """Refuse an output path that cannot be written, before minutes of work are spent."""
    from .api import RequestError
    from .files import output_problem

    problem = output_problem(out)
    if problem:
        raise RequestError(f"--out {out} {problem}")


@contextmanager
def _ctrl_c_cancels():
    """A cancel event that Ctrl-C sets while the block runs (the run stops at its next check,
    within a second); a second Ctrl-C interrupts at once; the previous handler comes back after.
    Cancelling through the event rather than letting KeyboardInterrupt fly keeps the exit status
    130 even when the interrupt would land inside a library's own call into Python."""
    import signal
    import threading

    event = threading.Event()
    before = signal.getsignal(signal.SIGINT)
    # signals reach the main thread only (an embedding caller cancels its own way); an ignored
    # Ctrl-C stays ignored
    if threading.current_thread() is not threading.main_thread() or before is not signal.default_int_handler:
        yield event
        return

    def on_sigint(signum, frame):
        if event.is_set():
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        event.set()

    signal.signal(signal.SIGINT, on_sigint)
    try:
        yield event
    finally:
        signal.signal(signal.SIGINT, before)


def _cmd_generate(args) -> int:
    from .api import generate

    req = _request_from_args(args)
    out = Path(args.out)
    if out.suffix != ".npz":
        from .api import RequestError

        raise RequestError(f"--out must end in .npz, got {out.name}")
    _check_writable(out)
    with _ctrl_c_cancels() as cancel:
        m = generate(req, progress=_Progress(not args.quiet), cancel=cancel)
    paths = [m.save(out)]
    for i, alt in enumerate(m.alternatives, 1):
        paths.append(alt.save(out.with_name(f"{out.stem}_{i}.npz")))
    for w in m.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {', '.join(str(p) for p in paths)} ({len(m.frames)} frames at {m.fps:g} fps, "
          f"{m.timings['total']:.1f} s)")
    for k, v in m.metrics.items():
        print(f"  {k:28s} {v:.4g}")
    return 0


def _cmd_evaluate(args) -> int:
    import json

    import numpy as np

    from .api import GraspMotion, RequestError, _object_geometry, get_body, load_motion_npz, object_track, motion_metrics

    req = _request_from_args(args)
    d = load_motion_npz(args.motion_npz)
    frames, R, t = object_track(req)
    if len(d["trans"]) != len(frames):
        raise RequestError(f"{args.motion_npz} has {len(d['trans'])} frames, the motion file {len(frames)}: "
                           "evaluate a result against the motion it was generated for")
    g = _object_geometry(req)
    gender = str(d.get("gender", np.array("neutral")))
    body = get_body(args.body_model, gender)
    P = np.tile(np.eye(4), (len(frames), 1, 1))
    P[:, :3, :3], P[:, :3, 3] = R, t
    m = GraspMotion(fps=float(req.fps), frames=frames, trans=d["trans"], poses=d["poses"].reshape(len(frames), -1),
                    betas=d["betas"], gender=gender, contact=np.zeros((len(frames), 2), bool), object_poses=P,
                    body_model=str(d.get("body_model", "")), seed=0)
    metrics = motion_metrics(body, m, g, every=max(1, int(round(req.fps / 15.0))))  # as generate
    if args.json:  # strict JSON: a metric that does not apply (NaN, e.g. no rest before a reach) is null
        print(json.dumps({k: (None if v != v else v) for k, v in metrics.items()}, indent=1))
    else:
        for k, v in metrics.items():
            print(f"{k:28s} {v:.4g}")
    return 0


def _cmd_export(args) -> int:
    """A run folder's model -> a release folder (bfloat16 weights by default), loadable as --model."""
    import json

    import torch

    from .checkpoint import load_model, save_model

    m = load_model(args.run)
    cfg = dict(m.config)
    cfg["released_from"] = {"run": Path(args.run).name, "steps": cfg.get("steps"), "note": args.note}
    out = save_model(args.out, m.net, m.stats, m.basis, cfg, dtype=torch.bfloat16 if not args.fp32 else None,
                     extra=m.extra)
    load_model(out)  # it loads back
    size = sum(f.stat().st_size for f in Path(out).iterdir()) / 1e6
    print(f"exported {args.run} (step {cfg.get('steps')}) to {out} ({size:.1f} MB)")
    print(json.dumps(cfg["released_from"]))
    return 0


def _cmd_bench(args) -> int:
    from .bench import run_bench

    return run_bench(model=args.model, quick=args.quick)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffgrasp", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def body_opts(sp):
        sp.add_argument("--body", default=None,
                        help="SMPL-X folder or .npz (default: $DIFFGRASP_SMPLX_DIR, else the bundled free body)")
        sp.add_argument("--gender", default="neutral", help="neutral, male or female (real SMPL-X only)")
        sp.add_argument("--betas", default=None, help="comma-separated shape coefficients, e.g. 1.5,0,-1")

    d = sub.add_parser("demo", help="the main job: a grasp for the bundled mug example (out/demo.npz, .gif, .blend)")
    d.add_argument("--out-dir", default="out")
    d.add_argument("--model", default=None, help="model folder (default: the bundled model)")
    d.add_argument("--samples", type=int, default=2, help="candidates; the most plausible is kept")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)

    bp = sub.add_parser("body-picture", help="render a body in T-pose, a reach pose and fists")
    body_opts(bp)
    bp.add_argument("--out", default="free_body.png")
    bp.set_defaults(func=_cmd_body_picture)

    bb = sub.add_parser("build-body", help="rebuild the free SMPL-X-format body from anny (about a minute)")
    bb.add_argument("--out", default=str(CHECKOUT / "models" / "body" / "smplx" / "SMPLX_NEUTRAL.npz"))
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

    ge = sub.add_parser("generate", help="generate a grasp motion for an object motion (MOTION.json)")
    ge.add_argument("--object", required=True, help="object mesh (obj, ply, stl, glb, off) in its local frame, metres")
    ge.add_argument("--motion", required=True,
                    help='MOTION.json: {"fps": F, "keyframes": [{"frame", "location", "rotation_quaternion"}]} '
                         'or {"fps": F, "matrices": [4x4, ...]} (world, metres, z-up, floor 0)')
    ge.add_argument("--out", required=True, help="OUT.npz (more candidates: OUT_1.npz, ...)")
    options.add_flags(ge)  # the generation settings (options.SETTINGS)
    ge.add_argument("--body-model", default=None,
                    help="folder with your SMPL-X files (default: $DIFFGRASP_SMPLX_DIR if set, else the free body)")
    ge.add_argument("--gender", default="neutral", help="neutral, male or female (with real SMPL-X files)")
    ge.add_argument("--betas", default=None, help="comma-separated shape coefficients (up to 10)")
    ge.add_argument("--start", default=None, help="X,Y,HEADING: pin the pelvis' start (m, m, radians from +x)")
    ge.add_argument("--model", default=None, help="model folder (default: the bundled model; for a baseline, "
                    "the folder of its stage networks, default models/baselines)")
    ge.add_argument("--method", choices=["diffgrasp", "omomo", "omomo-v2", "omomo-v3"], default="diffgrasp",
                    help="DiffGrasp (default) or one of the paper's OMOMO baselines (no guidance)")
    ge.add_argument("--quiet", action="store_true", help="no progress bar")
    ge.set_defaults(func=_cmd_generate)

    ev = sub.add_parser("evaluate", help="plausibility metrics of a generated motion")
    ev.add_argument("motion_npz", help="a generated OUT.npz")
    ev.add_argument("--object", required=True)
    ev.add_argument("--motion", required=True, help="the MOTION.json it was generated for")
    ev.add_argument("--body-model", default=None)
    ev.add_argument("--json", action="store_true", help="print JSON")
    ev.set_defaults(func=_cmd_evaluate)

    be = sub.add_parser("bench", help="time the default and the paper-faithful sampler (30 frames, 10 s)")
    be.add_argument("--model", default=None)
    be.add_argument("--quick", action="store_true", help="the 30-frame clip only")
    be.set_defaults(func=_cmd_bench)

    ex = sub.add_parser("export", help="copy a trained run's model to a release folder (bfloat16 weights)")
    ex.add_argument("run", help="the training run folder")
    ex.add_argument("out", help="e.g. models/diffgrasp_small")
    ex.add_argument("--fp32", action="store_true", help="keep float32 weights")
    ex.add_argument("--note", default="", help="a note stored in config.json")
    ex.set_defaults(func=_cmd_export)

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
    except (BodyModelError, CheckpointError, DataError, GeometryError, RequestError, TrainError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (Cancelled, KeyboardInterrupt):  # Esc in Blender, Ctrl-C here: nothing is written
        print("\ncancelled" + (": nothing was written" if args.func is _cmd_generate else ""), file=sys.stderr)
        return 130
    except OSError as e:  # a file that cannot be read or written: say which, no traceback
        print(f"error: {e.strerror or e}{f': {e.filename}' if e.filename else ''}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
