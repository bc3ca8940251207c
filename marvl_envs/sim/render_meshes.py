"""Render-only simplified meshes (``render_quality="decimated"``): the same scene drawn with fewer triangles.

Mesa's software renderer is geometry-bound on Meta-World (its Sawyer meshes carry ~68k faces, most in
the arm), so drawing decimated copies of the large meshes cuts the frame's cost while physics keeps
every original mesh: the decimated meshes live in a second, render-only ``MjModel`` compiled from the
same XML, and frames are drawn from it with the simulation's ``MjData`` (the two models have the same
bodies, joints and geoms, so the data's poses place every geom). Visual fields a backend may change at
run time (colours, sizes, materials) are copied from the simulation model before each frame.

Measured (``python bench/bench_mesh_decimation.py``): see docs/site/performance.md, "Rendering".
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from marvl_envs.errors import MarvlRuntimeError

REDUCTION = 0.9  # share of a large mesh's faces removed
MIN_FACES = 1000  # meshes with fewer faces are kept as they are (the table, drawers, handles)
KEEP_FACES = 500  # a decimated mesh keeps at least this many faces
# model fields the renderer reads that a backend may change after compiling (Meta-World recolours
# and resizes geoms and sites per task); copied into the render model before each frame
VISUAL_FIELDS = ("geom_rgba", "geom_size", "geom_matid", "site_rgba", "site_size", "mat_rgba", "light_pos", "light_dir")


def _simplify(verts: np.ndarray, faces: np.ndarray, reduction: float) -> tuple[np.ndarray, np.ndarray]:
    try:
        import fast_simplification
    except ImportError as exc:
        raise MarvlRuntimeError(
            "render_quality='decimated' needs the package 'fast-simplification' (pip install fast-simplification, "
            "or the [metaworld]/[robotics] extras); or use render_quality='fast'"
        ) from exc
    v2, f2 = fast_simplification.simplify(verts.astype(np.float32), faces.astype(np.int64), target_reduction=reduction)
    return np.asarray(v2, np.float64), np.asarray(f2, np.int32)


@functools.lru_cache(maxsize=32)
def _decimated(xml_path: str, reduction: float) -> tuple[Any, dict[str, int]]:
    import mujoco

    original = mujoco.MjModel.from_xml_path(xml_path)
    spec = mujoco.MjSpec.from_file(xml_path)
    faces_before = int(original.mesh_facenum.sum())
    for i in range(original.nmesh):
        count = int(original.mesh_facenum[i])
        if count < MIN_FACES:
            continue
        va, vn = original.mesh_vertadr[i], original.mesh_vertnum[i]
        fa = original.mesh_faceadr[i]
        # the compiled vertices are in the mesh's own frame (MuJoCo recentres a mesh at its inertial frame
        # and moves the geom by that offset), so the decimated copy is given in that frame with no offset
        verts, faces = _simplify(
            original.mesh_vert[va : va + vn],
            original.mesh_face[fa : fa + count],
            min(reduction, 1 - KEEP_FACES / count),
        )
        mesh = spec.mesh(original.mesh(i).name)
        mesh.file = ""
        mesh.uservert = verts.reshape(-1).tolist()
        mesh.userface = faces.reshape(-1).tolist()
        mesh.usernormal = []
        mesh.scale = [1.0, 1.0, 1.0]
        mesh.refpos = [0.0, 0.0, 0.0]
        mesh.refquat = [1.0, 0.0, 0.0, 0.0]
    model = spec.compile()
    return model, {"faces_before": faces_before, "faces_after": int(model.mesh_facenum.sum())}


def render_model(sim_model: Any, xml_path: str, reduction: float = REDUCTION) -> Any:
    """A render-only copy of ``sim_model`` (compiled from ``xml_path``) with its large meshes decimated.

    Shared by every env of the same XML in a process (the visual fields are refreshed per frame)."""
    model, _ = _decimated(str(xml_path), float(reduction))
    for name in ("nbody", "ngeom", "nsite", "ncam", "nlight", "nq"):
        if getattr(model, name) != getattr(sim_model, name):
            raise MarvlRuntimeError(
                f"render_quality='decimated': the model compiled from {xml_path} differs from the simulated one "
                f"({name}: {getattr(model, name)} vs {getattr(sim_model, name)}); use render_quality='fast'"
            )
    return model


def face_counts(xml_path: str, reduction: float = REDUCTION) -> dict[str, int]:
    """Faces before and after decimation, for benchmarks and docs."""
    return dict(_decimated(str(xml_path), float(reduction))[1])


def sync_visuals(render: Any, sim: Any) -> None:
    """Copy the fields the renderer reads and a backend may change at run time."""
    for name in VISUAL_FIELDS:
        getattr(render, name)[:] = getattr(sim, name)
    render.vis.global_.fovy = sim.vis.global_.fovy


__all__ = [
    "KEEP_FACES",
    "MIN_FACES",
    "REDUCTION",
    "VISUAL_FIELDS",
    "face_counts",
    "render_model",
    "sync_visuals",
]
