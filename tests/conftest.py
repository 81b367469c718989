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
# modules the test command installs (the dev extra): missing, their tests fail rather than skip
REQUIRED = {m for m in os.environ.get("DIFFGRASP_TEST_REQUIRE", "").split(",") if m}


def need(module: str):
    """The module, imported; where it is not installed its test is skipped, unless the test
    command requires it (``DIFFGRASP_TEST_REQUIRE``, set by scripts/test.sh): then it fails."""
    if module in REQUIRED:
        import importlib

        try:
            return importlib.import_module(module)
        except ImportError as e:
            pytest.fail(f"{module} is required by the test command and cannot be imported: {e}")
    return pytest.importorskip(module)


@pytest.fixture(scope="session")
def body64():
    import torch

    from diffgrasp_core.body.model import load_body_model

    return load_body_model(dtype=torch.float64)


@pytest.fixture(scope="session")
def body_data():
    from diffgrasp_core.body.model import read_model_file

    return read_model_file(FREE_BODY)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """A tiny network trained for a few steps on the fixture data (mechanics, not quality)."""
    from diffgrasp_core.data.fixture import write_fixture_dataset
    from diffgrasp_core.train import TrainConfig, train

    root = write_fixture_dataset(tmp_path_factory.mktemp("fx"), n_clips=4, frames=48)
    out = root / "model"
    train(TrainConfig(data=str(root), out=str(out), preset="tiny", steps=20, batch=4, workers=0, log_every=10,
                      ckpt_every=100, val_every=1000, stats_windows=20, stride=6), progress=lambda *a: None)
    return out
