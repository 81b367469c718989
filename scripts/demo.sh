#!/usr/bin/env bash
# The main job. Until a trained model exists: load the bundled free body and render it posed.
source "$(dirname "$0")/_env.sh" viz
exec .venv/bin/python -m diffgrasp_core demo "$@"
