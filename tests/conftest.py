import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# caches inside the repo, nothing written to $HOME
os.environ.setdefault("XDG_CACHE_HOME", str(REPO / ".cache"))
os.environ.setdefault("ANNY_CACHE_DIR", str(REPO / ".cache" / "anny"))
os.environ.setdefault("MPLCONFIGDIR", str(REPO / ".cache" / "matplotlib"))
os.environ.pop("DIFFGRASP_SMPLX_DIR", None)

FREE_BODY = REPO / "models" / "body" / "smplx" / "SMPLX_NEUTRAL.npz"


@pytest.fixture(scope="session")
def body64():
    import torch

    from diffgrasp_core.body.model import load_body_model

    return load_body_model(dtype=torch.float64)


@pytest.fixture(scope="session")
def body_data():
    from diffgrasp_core.body.model import read_model_file

    return read_model_file(FREE_BODY)
