"""SMPL-X-format body: loading, skinning, vertex sets; the free-body builder (free_body.py)."""
from .model import BodyModel, BodyModelData, BodyModelError, BodyOutput, find_model_file, load_body_model, read_model_file

__all__ = ["BodyModel", "BodyModelData", "BodyModelError", "BodyOutput", "find_model_file",
           "load_body_model", "read_model_file"]
