"""The free-body builder runs from anny and gives a body with the same conventions."""
import numpy as np
import pytest
import torch

from diffgrasp_core.body.model import BodyModel, read_model_file

from .conftest import FREE_BODY, need


def test_builder_small_run_matches_the_committed_body(tmp_path):
    need("anny")
    from diffgrasp_core.body.free_body import write_free_body

    out = write_free_body(tmp_path / "smplx" / "SMPLX_NEUTRAL.npz", n_samples=48, seed=1, progress=lambda *a: None)
    data = read_model_file(out)
    ref = read_model_file(FREE_BODY)
    assert data.v_template.shape == ref.v_template.shape
    # same vertex order and topology; anny splits a few quads along the other diagonal on some
    # CPUs (its triangulation reads float geometry: 12 of 27,420 triangles on an AMD EPYC), so
    # those may differ, covering the same vertices
    same = np.all(np.asarray(data.faces) == np.asarray(ref.faces), 1)
    assert same.mean() > 0.999
    assert set(np.asarray(data.faces)[~same].ravel()) == set(np.asarray(ref.faces)[~same].ravel())
    assert np.abs(data.v_template - ref.v_template).max() < 0.03  # another sample of the same population
    assert np.abs(data.J_regressor @ data.v_template - ref.J_regressor @ ref.v_template).max() < 0.03
    assert data.info["n_samples"] == 48 and data.info["pca_explained_10"] > 0.99
    body = BodyModel(data, dtype=torch.float64)
    b = torch.zeros(1, 10, dtype=torch.float64)
    b[0, 0] = 2
    tall = body(torch.eye(3, dtype=torch.float64).expand(1, 55, 3, 3), b, vertices="all").vertices[0]
    assert tall[:, 1].max() - tall[:, 1].min() > data.v_template[:, 1].max() - data.v_template[:, 1].min() + 0.05
