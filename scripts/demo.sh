#!/usr/bin/env bash
# The main job: set up .venv (with bpy, to write a .blend) and generate a grasp for the bundled
# example (a YCB mug lifted to the mouth) with the bundled model: out/demo.npz, .gif, .blend.
source "$(dirname "$0")/_env.sh" demo
exec .venv/bin/python -m diffgrasp_core demo "$@"
