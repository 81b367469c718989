"""Object geometry: meshes, the Basis Point Set, signed distances (grid + exact).

All in the object's own frame unless a function says otherwise; metres. A posed object at frame
t maps an object-frame point p to world ``R_t @ p + t_t``.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
MAX_FACES = 200_000  # denser meshes are simplified (``simplify``) for the distance field and metrics
SDF_CHUNK = 16384  # points per native distance call (``ObjectGeometry.exact_sdf``)


class GeometryError(ValueError):
    """An object mesh could not be used; the message says why and what to do."""


@dataclass
class SDFGrid:
    """Signed distance sampled on a regular grid (negative inside).

    values (R, R, R) indexed [z, y, x] (grid_sample's D, H, W); lo, hi (3,) the box corners."""
    values: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor

    @property
    def cell_diagonal(self) -> float:
        """The diagonal of one grid cell (m): where the grid reads farther than this from 0, its
        sign is the true sign (the true SDF is 1-Lipschitz and the grid interpolates its samples)."""
        n = self.values.shape[0] - 1
        return float(((self.hi - self.lo) / n).norm())

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """(..., 3) object-frame points -> (...,) trilinear signed distance, differentiable.
        Outside the box: the border value plus the distance to the box, so far points read far."""
        return grid_sdf(self.values[None], self.lo[None], self.hi[None], points.reshape(1, -1, 3)).reshape(points.shape[:-1])

    def to(self, *args, **kwargs) -> "SDFGrid":
        return SDFGrid(self.values.to(*args, **kwargs), self.lo.to(*args, **kwargs), self.hi.to(*args, **kwargs))


def grid_sdf(values: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Batched SDF grid query. values (B, R, R, R) [z, y, x]; lo, hi (B, 3); points (B, N, 3)
    -> (B, N). One grid per batch item, so a batch can mix objects."""
    lo_, hi_ = lo[:, None, :], hi[:, None, :]
    inside = torch.maximum(torch.minimum(points, hi_), lo_)
    outside = (points - inside).norm(dim=-1)
    g = (2 * (inside - lo_) / (hi_ - lo_) - 1).to(values.dtype)  # [-1, 1], (x, y, z) order
    v = torch.nn.functional.grid_sample(values[:, None], g[:, :, None, None, :], mode="bilinear",
                                        padding_mode="border", align_corners=True)
    return v[:, 0, :, 0, 0] + outside.to(values.dtype)


@dataclass
class ObjectGeometry:
    """One rigid object. ``vertices``/``faces`` is the full mesh (metrics, exact SDF);
    ``surface_points`` an area-uniform resample used for conditioning (BPS); ``centroid`` the
    surface centroid in the object frame."""
    name: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    surface_points: np.ndarray  # (S, 3) float64
    centroid: np.ndarray  # (3,)
    simplified_from: int = 0  # the triangle count of the mesh given, when it was simplified (MAX_FACES)
    _tree: object = field(default=None, repr=False)
    _sdf: SDFGrid | None = field(default=None, repr=False)
    _aabb: object = field(default=None, repr=False)

    @property
    def extent(self) -> float:
        """Largest side of the bounding box (m)."""
        return float(np.ptp(self.vertices, axis=0).max())

    @property
    def tree(self):
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree(self.surface_points, leafsize=64)
        return self._tree

    def exact_sdf(self, points: np.ndarray, sign: np.ndarray | None = None, cancel=None,
                  chunk: int = SDF_CHUNK) -> np.ndarray:
        """(N, 3) object-frame points -> (N,) exact signed distance (negative inside): the
        distance to the nearest triangle, the sign from the generalised winding number, which is
        right for open and non-manifold meshes too (inside = |winding number| > 0.5, so also with
        inverted normals). ``sign``
        (N,) of -1 / +1 where the sign is already known for certain (0: unknown) skips the
        winding number there (its cost is most of this function's). Computed in chunks of
        ``chunk`` points (native calls hold Python's lock: other threads, a UI among them, run
        between chunks), calling ``cancel()`` (raises to stop) before each."""
        import igl

        P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(P) == 0:
            return np.zeros(0)
        if self._aabb is None:
            tree = igl.AABB()
            tree.init(self.vertices, self.faces)
            self._aabb = tree
        d = np.empty(len(P))
        for s in range(0, len(P), chunk):
            if cancel is not None:
                cancel()
            d[s:s + chunk] = np.sqrt(self._aabb.squared_distance(self.vertices, self.faces, P[s:s + chunk])[0])
        if sign is None:
            sign = np.zeros(len(P))
        sign = np.asarray(sign, dtype=np.float64).reshape(-1).copy()
        unknown = np.flatnonzero(sign == 0)
        # the winding number's tree is rebuilt per call: chunks of at least a few times the faces
        wchunk = max(chunk, 4 * len(self.faces))
        for s in range(0, len(unknown), wchunk):
            if cancel is not None:
                cancel()
            idx = unknown[s:s + wchunk]
            w = igl.fast_winding_number(self.vertices, self.faces, np.ascontiguousarray(P[idx]))
            sign[idx] = np.where(np.abs(w) > 0.5, -1.0, 1.0)  # |w|: inside also with inverted normals
        return sign * d

    def sdf_grid(self, resolution: int = 64, padding: float = 0.05, cancel=None) -> SDFGrid:
        """The SDF on a grid over the bounding box grown by ``padding`` (cached per object);
        ``cancel`` as in ``exact_sdf``."""
        if self._sdf is None or self._sdf.values.shape[0] != resolution:
            lo = self.vertices.min(0) - padding
            hi = self.vertices.max(0) + padding
            axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
            z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
            pts = np.stack([x, y, z], -1).reshape(-1, 3)
            vals = self.exact_sdf(pts, cancel=cancel).reshape(resolution, resolution, resolution)
            self._sdf = SDFGrid(torch.as_tensor(vals, dtype=torch.float32), torch.as_tensor(lo, dtype=torch.float32),
                                torch.as_tensor(hi, dtype=torch.float32))
        return self._sdf


_SDF_MEMORY: dict = {}


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/diffgrasp (or ~/.cache/diffgrasp): SDF grids and BPS windows."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "diffgrasp"


def cached_sdf(geom: "ObjectGeometry", resolution: int = 64, cache_dir: str | Path | None = None,
               file: str | Path | None = None, cancel=None) -> SDFGrid:
    """The object's SDF grid, computed once: kept in memory (keyed by the mesh's bytes) and on
    disk, at ``file`` if given (the generator keeps its grids next to its meshes) or in
    ``cache_dir`` (default :func:`default_cache_dir`). Files are written atomically, so processes
    sharing a cache never read half a file; a read-only cache is only slower."""
    # "abs-winding": the sign counts |winding number| (right with inverted normals too)
    key = hashlib.sha1(geom.vertices.tobytes() + geom.faces.tobytes() + str(resolution).encode()
                       + b"abs-winding").hexdigest()[:20]
    if key in _SDF_MEMORY:
        return _SDF_MEMORY[key]
    f = Path(file) if file else (Path(cache_dir) if cache_dir else default_cache_dir()) / f"sdf_{key}.npz"
    try:
        with np.load(f) as z:
            grid = SDFGrid(torch.as_tensor(z["values"]), torch.as_tensor(z["lo"]), torch.as_tensor(z["hi"]))
        if grid.values.shape[0] != resolution:
            raise ValueError("another resolution")
    except (OSError, ValueError, KeyError, EOFError):  # absent, partly written or stale
        grid = geom.sdf_grid(resolution, cancel=cancel)
        try:
            f.parent.mkdir(parents=True, exist_ok=True)
            tmp = f.with_name(f".{f.stem}.{os.getpid()}.tmp.npz")
            np.savez(tmp, values=grid.values.numpy(), lo=grid.lo.numpy(), hi=grid.hi.numpy())
            os.replace(tmp, f)
        except OSError:
            pass
    geom._sdf = grid
    _SDF_MEMORY[key] = grid
    return grid


def object_from_arrays(vertices, faces, name: str = "object", n_surface: int = 4000, seed: int = 0,
                       check=None) -> ObjectGeometry:
    """Build an ObjectGeometry from arrays (metres, object frame). ``check()``: called between
    the steps of a long build (it may raise to stop it: a cancelled request)."""
    import trimesh

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise GeometryError(f"object {name!r}: needs vertices (N, 3) and triangle faces (F, 3), got {v.shape} and {f.shape}")
    if not np.isfinite(v).all():
        raise GeometryError(f"object {name!r}: vertices contain NaN or infinity")
    if f.min() < 0 or f.max() >= len(v):
        raise GeometryError(f"object {name!r}: face indices out of range for {len(v)} vertices")
    used = np.unique(f)
    if len(used) < len(v):  # loose vertices (no face) would stretch the size check and the SDF grid
        remap = np.full(len(v), -1, np.int64)
        remap[used] = np.arange(len(used))
        v, f = v[used], remap[f]
    simplified_from = 0
    if len(f) > MAX_FACES:
        simplified_from = len(f)
        v, f = simplify(v, f, MAX_FACES, check=check)
    if check is not None:
        check()
    mesh = trimesh.Trimesh(v, f, process=False)
    area = float(mesh.area)
    if area <= 1e-10:
        raise GeometryError(f"object {name!r}: the mesh has no surface area (degenerate triangles)")
    ext = float(np.ptp(v, axis=0).max())
    if ext > 5.0:
        raise GeometryError(f"object {name!r} is {ext:.1f} m across: meshes must be in metres "
                            "(a mesh in millimetres or centimetres needs scaling, e.g. 0.001 or 0.01)")
    # area-uniform resample, seeded (trimesh's sampler takes a seed)
    pts, fid = trimesh.sample.sample_surface(mesh, n_surface, seed=seed)
    tri_c = mesh.triangles_center
    centroid = (tri_c * mesh.area_faces[:, None]).sum(0) / area
    return ObjectGeometry(name=name, vertices=v, faces=f, surface_points=np.asarray(pts, dtype=np.float64),
                          centroid=centroid, simplified_from=simplified_from)


def simplify(v: np.ndarray, f: np.ndarray, max_faces: int, check=None) -> tuple[np.ndarray, np.ndarray]:
    """A mesh with at most ``max_faces`` triangles by vertex clustering: vertices merged per cell
    of a regular grid (the cell grown until the faces fit), each cluster at its mean, triangles
    that collapse dropped. Keeps the shape to about a cell (a 10 cm object with a million
    triangles: cells under a millimetre). ``check()`` is called before each try of a cell size."""
    lo = v.min(0)
    ext = float(np.ptp(v, axis=0).max())
    cells = 512
    while True:
        if check is not None:
            check()
        cell = ext / cells
        q = np.floor((v - lo) / cell).astype(np.int64)
        key = (q[:, 0] * (cells + 1) + q[:, 1]) * (cells + 1) + q[:, 2]
        uniq, inv = np.unique(key, return_inverse=True)
        f2 = inv[f]
        keep = (f2[:, 0] != f2[:, 1]) & (f2[:, 1] != f2[:, 2]) & (f2[:, 0] != f2[:, 2])
        f2 = f2[keep]
        f2 = np.unique(np.sort(f2, axis=1), axis=0, return_index=True)[1]
        f2 = inv[f][keep][np.sort(f2)]
        if len(f2) <= max_faces or cells <= 16:
            break
        cells = int(cells / 1.4)
    n = len(uniq)
    v2 = np.stack([np.bincount(inv, weights=v[:, i], minlength=n) for i in range(3)], 1) / np.bincount(inv, minlength=n)[:, None]
    used = np.unique(f2)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(len(used))
    return v2[used], remap[f2]


def load_object(path: str | Path, name: str | None = None, scale: float = 1.0, n_surface: int = 4000,
                check=None) -> ObjectGeometry:
    """Load a mesh file trimesh reads (obj, ply, stl, glb, off), in metres (times ``scale``).
    Multi-part scenes are merged into one rigid object. ``check``: as ``object_from_arrays``."""
    import trimesh

    from .files import input_problem

    p = Path(path)
    problem = input_problem(p)
    if problem:
        raise GeometryError(f"object mesh {p} {problem}")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise GeometryError(f"{p}: unsupported mesh format {p.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(p, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for bad files
        raise GeometryError(f"{p}: could not be read as a mesh ({type(e).__name__}: {e})") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise GeometryError(f"{p}: holds no triangles (a point cloud or an empty scene?)")
    if check is not None:
        check()
    return object_from_arrays(np.asarray(loaded.vertices) * scale, loaded.faces, name or p.stem, n_surface=n_surface,
                              check=check)


# --- Basis Point Set ---
def make_bps_basis(n: int = 1024, radius: float = 0.4, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform in a ball of fixed ``radius`` (not scaled per object, so absolute
    size stays visible), seeded; stored with the model."""
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = radius * rng.random(n) ** (1 / 3)
    return (d * r[:, None]).astype(np.float32)


def bps_encode(geom: ObjectGeometry, basis: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
               workers: int = 2) -> np.ndarray:
    """Per frame, the world offset from each basis point (placed around the posed object's
    centroid, world-aligned) to the nearest point of the posed surface.

    rotations (T, 3, 3), translations (T, 3) object poses -> (T, n, 3) float32. The KD-tree is
    built once in the object frame; the basis points are moved into that frame per frame."""
    R = np.asarray(rotations, dtype=np.float64)
    t = np.asarray(translations, dtype=np.float64)
    c_world = np.einsum("tij,j->ti", R, geom.centroid) + t  # (T, 3)
    b_world = c_world[:, None, :] + basis[None].astype(np.float64)  # (T, n, 3)
    b_obj = np.einsum("tji,tnj->tni", R, b_world - t[:, None, :])  # R^T (b - t)
    _, idx = geom.tree.query(b_obj.reshape(-1, 3), workers=workers)
    near = geom.surface_points[idx].reshape(b_obj.shape)
    return np.einsum("tij,tnj->tni", R, near - b_obj).astype(np.float32)
