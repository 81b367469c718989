#!/usr/bin/env bash
# The test suite (sets up .venv with the dev extra: pytest, bpy, smplx, anny).
source "$(dirname "$0")/_env.sh" dev
# the dev extra installs these: a test that needs one fails (not skips) where it cannot be imported
export DIFFGRASP_TEST_REQUIRE="${DIFFGRASP_TEST_REQUIRE-bpy,smplx,anny}"
exec .venv/bin/python -m pytest "$@"
