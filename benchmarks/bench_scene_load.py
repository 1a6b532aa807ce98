"""What reading a /2 scene costs, and where the time goes (issue 10 §7's checks).

    python benchmarks/bench_scene_load.py [--repeats 7] [--profile]

The scene: the default case with a 49,664-face skin (the torso cylinder in 96 rings of
256 quads, with fan caps) and 7 icosphere organs of 5,120 faces each (binary STL), written
to a temporary folder. Measures, medians of ``--repeats`` runs in this one process:

* ``load_scene`` (read and check the JSON, read and repair the 8 meshes, check the anatomy);
* ``check_anatomy`` alone (what scene_checks.py does), and, for the ratio, the per-point
  way it replaced: ``SkinSurface.contains`` on every checked point and trimesh's
  ``signed_distance`` (an rtree per organ) for the tumour's depth in each organ;
* with ``--profile``: cProfile of one ``load_scene``, sorted by cumulative time.

The machine is shared: the 1-minute load average is printed first.
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import json
import os
import pstats
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from portopt_core.case.checks import check_anatomy
from portopt_core.case.io import default_scene, load_scene

TORSO_CENTRE = np.array([0.55, 0.0, 0.10])  # [m], base frame; axis +y
TORSO_RADIUS, TORSO_LENGTH = 0.11, 0.5  # [m]
#: Organ centres [m] inside the torso, none holding the default tumour.
PLACES = [(0.50, -0.005, 0.06), (0.60, 0.015, 0.06), (0.47, 0.15, 0.10), (0.63, 0.15, 0.10),
          (0.55, -0.15, 0.06), (0.55, 0.0, 0.02), (0.55, -0.18, 0.15)]  # fmt: skip


def ringed_torso(sections: int = 256, rings: int = 96) -> trimesh.Trimesh:
    """The torso cylinder as ``2·sections·(rings + 1)`` compact triangles [m]."""
    theta = 2 * np.pi * np.arange(sections) / sections
    y = np.linspace(-TORSO_LENGTH / 2, TORSO_LENGTH / 2, rings + 1)
    ring = np.column_stack([TORSO_RADIUS * np.cos(theta), np.zeros(sections),
                            TORSO_RADIUS * np.sin(theta)])  # fmt: skip
    side = (ring[None] + y[:, None, None] * [0.0, 1.0, 0.0]).reshape(-1, 3)
    vertices = np.vstack([side, [[0.0, y[0], 0.0], [0.0, y[-1], 0.0]]]) + TORSO_CENTRE
    k, j = np.meshgrid(np.arange(rings), np.arange(sections), indexing="ij")
    a, b = k * sections + j, k * sections + (j + 1) % sections
    quads = np.concatenate([np.stack([a, b + sections, b], -1),
                            np.stack([a, a + sections, b + sections], -1)])  # fmt: skip
    j = np.arange(sections)
    low, high, top = len(side), len(side) + 1, rings * sections
    fans = np.concatenate([np.column_stack([np.full(sections, low), j, (j + 1) % sections]),
                           np.column_stack([np.full(sections, high), top + (j + 1) % sections,
                                            top + j])])  # fmt: skip
    mesh = trimesh.Trimesh(vertices, np.vstack([quads.reshape(-1, 3), fans]), process=False)
    if mesh.volume < 0:
        mesh.invert()
    assert mesh.is_watertight
    return mesh


def write_case(folder: Path) -> Path:
    ringed_torso().export(folder / "skin.stl")
    doc = copy.deepcopy(default_scene().to_dict())
    doc["schema"] = "portopt.scene/2"
    doc["skin"] = {"mesh": "skin.stl"}
    doc["organs"] = []
    for i, centre in enumerate(PLACES):
        organ = trimesh.creation.icosphere(subdivisions=4, radius=0.05 if i < 2 else 0.03)
        organ.apply_translation(centre)
        organ.export(folder / f"organ_{i}.stl")
        doc["organs"].append({"name": f"organ_{i}", "mesh": f"organ_{i}.stl"})
    path = folder / "scene.json"
    path.write_text(json.dumps(doc, indent=1))
    return path


def per_point_checks(scene) -> None:
    """The checks' queries as they were before (each point its own winding number)."""
    skin = scene.skin.surface()
    z = np.linspace(scene.region.z_min_m, scene.region.z_max_m, 7)
    skin.contains(scene.torso.center_m + z[:, None] * scene.torso.axis)
    skin.contains(scene.tumor.center_m.reshape(1, 3))
    skin.contains(scene.tumor.contour(64))
    for organ in scene.organs:
        skin.contains(organ.center_m.reshape(1, 3))
        mesh = trimesh.Trimesh(organ.vertices_m, organ.faces, process=False)
        trimesh.proximity.signed_distance(mesh, scene.tumor.center_m.reshape(1, 3))


def median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    print(f"load average (1 min): {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        path = write_case(Path(tmp))
        scene = load_scene(path)  # warm: imports, numpy's first calls
        faces = [len(o.faces) for o in scene.organs]
        print(f"skin {len(scene.skin.data.faces):,} faces, organs {faces}")
        load = median_s(lambda: load_scene(path), args.repeats)
        checks = median_s(lambda: check_anatomy(scene), args.repeats)
        scene.skin.surface()  # built once, outside the timing (the old checks built it)
        before = median_s(lambda: per_point_checks(scene), max(3, args.repeats // 2))
        print(f"load_scene          {load * 1e3:8.1f} ms (median of {args.repeats})")
        print(f"check_anatomy       {checks * 1e3:8.1f} ms")
        print(f"per-point checks    {before * 1e3:8.1f} ms ({before / checks:.1f}x)")
        if args.profile:
            prof = cProfile.Profile()
            prof.enable()
            load_scene(path)
            prof.disable()
            pstats.Stats(prof).sort_stats("cumulative").print_stats(18)


if __name__ == "__main__":
    main()
