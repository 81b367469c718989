"""Where the bundled files are: the free body, the bundled model and baselines, the example and
the Blender add-on's scripts.

In a checkout (or an editable install) they are the repository's own ``models/``, ``examples/``
and ``blender_addon/``. A wheel (``pip install .``) installs copies of them under
``<prefix>/share/diffgrasp/`` (``sys.prefix``: the virtual environment). ``DIFFGRASP_SHARE``,
when set, names a folder laid out the same way and is looked in first.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

CHECKOUT = Path(__file__).resolve().parents[1]
INSTALLED = Path(sys.prefix) / "share" / "diffgrasp"


def roots() -> list[Path]:
    """The folders looked in, in order."""
    out = []
    env = os.environ.get("DIFFGRASP_SHARE")
    if env:
        out.append(Path(env).expanduser())
    return out + [CHECKOUT, INSTALLED]


def shared(*parts: str) -> Path:
    """The bundled file or folder ``parts`` (e.g. ``shared("models", "diffgrasp_small")``): the
    first root that has it, else the path under the checkout (whose absence the caller reports)."""
    for root in roots():
        p = root.joinpath(*parts)
        if p.exists():
            return p
    return CHECKOUT.joinpath(*parts)
