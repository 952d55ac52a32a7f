"""surfkf.io: the only place that knows file formats.

Readers return float64 arrays and raise one typed error naming the file
(:class:`~surfkf.errors.MissingInputError` or :class:`~surfkf.errors.FormatError`, both
:class:`~surfkf.errors.SurfkfError`); writers are atomic.

========================  ===============================================================
``read_points``           .ply .pcd .xyz .txt .npy .npz -> :class:`PointSet`
``read_depth``            16-bit depth PNG + intrinsics -> :class:`PointSet` (sensor frame)
``read_mesh``             .ply .obj .off -> ``(V, F)``, order preserved
``load_sequence``         files / folders / JSON manifests / Stanford .conf -> :class:`Sequence`
``write_mesh_ply`` ...    atomic writers (PLY, JSON, PNG)
``save_checkpoint``       atomic pickle-free checkpoints; ``load_checkpoint`` -> ResumeError
========================  ===============================================================
"""

from .atomic import atomic_write
from .checkpoint import CHECKPOINT_VERSION, load_checkpoint, save_checkpoint
from .depth import Intrinsics, backproject, read_depth_png
from .manifest import Frame, Sequence, load_sequence, natural_key, quaternion_matrix, read_stanford_conf
from .pcd import read_pcd
from .ply import PlyData, PlyList, read_ply, read_ply_header
from .readers import (
    MESH_EXTENSIONS,
    POINT_EXTENSIONS,
    MeshData,
    PointSet,
    read_depth,
    read_mesh,
    read_mesh_data,
    read_points,
)
from .writers import to_jsonable, write_depth_png, write_json, write_mesh_ply, write_png, write_points_ply

__all__ = [
    "atomic_write",
    "CHECKPOINT_VERSION",
    "save_checkpoint",
    "load_checkpoint",
    "Intrinsics",
    "backproject",
    "read_depth_png",
    "Frame",
    "Sequence",
    "load_sequence",
    "natural_key",
    "quaternion_matrix",
    "read_stanford_conf",
    "read_pcd",
    "PlyData",
    "PlyList",
    "read_ply",
    "read_ply_header",
    "MESH_EXTENSIONS",
    "POINT_EXTENSIONS",
    "MeshData",
    "PointSet",
    "read_depth",
    "read_mesh",
    "read_mesh_data",
    "read_points",
    "to_jsonable",
    "write_depth_png",
    "write_json",
    "write_mesh_ply",
    "write_png",
    "write_points_ply",
]
