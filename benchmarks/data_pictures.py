"""Pictures of generated data for docs/: a contact sheet of several clips and a GIF of one.
Usage: .venv/bin/python benchmarks/data_pictures.py DATA_DIR [--out docs]"""
import argparse
import json
from pathlib import Path

import trimesh

from diffgrasp_core.body.model import load_body_model
from diffgrasp_core.data.clips import Clip
from diffgrasp_core.viz import render_clip_gif, render_clip_sheet


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--out", default="docs")
    ap.add_argument("--rows", type=int, default=6)
    a = ap.parse_args()
    root = Path(a.data)
    reg = json.loads((root / "objects.json").read_text())["objects"]
    files = sorted((root / "clips").glob("*.npz"))
    chosen, seen = [], set()
    for f in files:  # one clip per program first, then anything
        c = Clip.load(f)
        key = str(c.extra.get("program"))
        if key not in seen:
            seen.add(key)
            chosen.append(c)
        if len(chosen) == a.rows:
            break
    body = load_body_model()
    mesh = lambda c: trimesh.load(root / reg[c.object_id]["file"], process=False)  # noqa: E731
    print(render_clip_sheet(body, [(c, mesh(c)) for c in chosen], Path(a.out) / "synth_sheet.png", frames_per_clip=6))
    print(render_clip_gif(body, chosen[0], mesh(chosen[0]), Path(a.out) / "synth_clip.gif", every=3))


if __name__ == "__main__":
    main()
