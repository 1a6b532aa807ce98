"""Per-step cost of mesh organs against spheres, and the preparation of a mesh organ.

Issue 10's targets: per control step, two mesh kidneys cost ≤ 1.3× the two spheres (one
benchmark run); preparing a 50k-face organ takes ≤ 2 s and is cached by content.

    python benchmarks/bench_mesh_step.py [--ports 6] [--repeats 5]

The same ports are simulated with the default case (two 5 cm spheres) and with the two
kidneys as bean-shaped meshes (a deformed, bent ellipsoid of 11 × 6 × 4 cm, ~20k faces
each), alternating the two scenes so that the machine's drift hits both alike. Reported:
median µs per tracked control step of each, and their ratio. Then the cold and cached
preparation of one 81,920-face organ (above the 50k target; a fresh cache folder, so
"cold" really is cold).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh


def bean(center: np.ndarray, subdivisions: int = 5, bend: float = 0.35) -> trimesh.Trimesh:
    """A kidney-like bean [m]: an 11 × 6 × 4 cm ellipsoid bent round its short axis, with
    a dimple (the hilum) on its medial side; closed, non-convex."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = m.vertices.copy()
    v *= [0.03, 0.055, 0.02]
    # bend: shift x by a parabola in y (concave medial side), dimple at the middle
    v[:, 0] += bend * (v[:, 1] ** 2) / 0.055
    hilum = np.exp(-((v[:, 1] / 0.02) ** 2 + (v[:, 2] / 0.012) ** 2)) * (v[:, 0] > 0.01)
    v[:, 0] -= 0.012 * hilum
    out = trimesh.Trimesh(v + center, m.faces, process=False)
    return out


def mesh_scene(folder: Path):
    from portopt_core.case.io import default_scene, load_scene

    base = default_scene()
    doc = base.to_dict()
    doc["schema"] = "portopt.scene/2"
    for i, o in enumerate(base.organs):
        bean(o.center_m).export(folder / f"{o.name}.stl")
        doc["organs"][i] = {"name": o.name, "mesh": f"{o.name}.stl", "field_extent_m": 0.05}
    (folder / "scene.json").write_text(json.dumps(doc))
    return base, load_scene(folder / "scene.json")


def per_step_us(sim, ports) -> float:
    steps = 0
    t0 = time.perf_counter()
    for z, a in ports:
        steps += sim.run(z, a).steps
    return (time.perf_counter() - t0) / max(steps, 1) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ports", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["PORTOPT_CACHE_DIR"] = str(Path(tmp) / "cache")
        from portopt_core.sim.simulate import Simulator

        sphere, mesh = mesh_scene(Path(tmp))
        faces = [len(o.faces) for o in mesh.organs]
        ports = [(z, a) for z, a in sphere.region.ports() if 120 <= a <= 160][: args.ports]
        sims = {"spheres": Simulator(sphere), "meshes": Simulator(mesh)}
        for s in sims.values():  # compile, warm the caches
            s.run(*ports[0])
        times: dict[str, list[float]] = {k: [] for k in sims}
        for _ in range(args.repeats):
            for k, s in sims.items():
                times[k].append(per_step_us(s, ports))
        med = {k: statistics.median(v) for k, v in times.items()}
        print(f"ports {len(ports)} × repeats {args.repeats}; kidney meshes {faces} faces")
        for k, v in med.items():
            runs = ", ".join(f"{x:.1f}" for x in times[k])
            print(f"  {k:8s} median {v:6.1f} µs/step  (runs: {runs})")
        print(f"  ratio meshes/spheres {med['meshes'] / med['spheres']:.3f}  (target ≤ 1.3)")

        from portopt_core.case.sdf import build_sdf_grid

        # An organ above the 50k-face target: the bean at subdivision 6 (81,920 faces).
        big = bean(np.zeros(3), subdivisions=6)
        v, f = np.asarray(big.vertices), np.asarray(big.faces)
        cold, warm = [], []
        for r in range(3):
            os.environ["PORTOPT_CACHE_DIR"] = str(Path(tmp) / f"cold{r}")
            t0 = time.perf_counter()
            build_sdf_grid(v, f, margin_m=0.06)
            cold.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            build_sdf_grid(v, f, margin_m=0.06)
            warm.append(time.perf_counter() - t0)
        print(
            f"prepare a {len(f)}-face organ: cold median {statistics.median(cold):.2f} s "
            f"(target ≤ 2 s), cached {statistics.median(warm) * 1e3:.0f} ms"
        )


if __name__ == "__main__":
    main()
