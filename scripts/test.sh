#!/usr/bin/env bash
# The test suite (sets up .venv with the dev extra: pytest, bpy, smplx, anny).
source "$(dirname "$0")/_env.sh" dev
exec .venv/bin/python -m pytest "$@"
