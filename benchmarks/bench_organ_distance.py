"""What a mesh organ's distance costs: per control step, and to prepare (issue 10).

    python benchmarks/bench_organ_distance.py [--repeats 15] [--skip-exact]

Measures, on two kidney-like meshes (a bent ellipsoid, 11 × 6 × 5 cm, concave along its
inner side) of ~10k and ~50k faces:

* per step: the 34 tool points × 2 organs of the controller's level 3 (nearest point and
  v_rep), compiled, with (a) the two spheres' closed form, (b) the signed-distance grids
  (:func:`portopt_core.case.sdf.sample_packed`), (c) coal (pinocchio's collision
  library): the distance from a point (``coal.Sphere(1e-6)``) to a ``BVHModelOBBRSS`` of
  the mesh, one query per point (68 a step) — unsigned, and from Python, as coal offers
  no compiled entry for a numba kernel;
* preparation of one grid: cold (``cache=False``; numba's compiled code already cached on
  disk) and a cache hit; and, unless ``--skip-exact``, the alternative of an exact
  library query at every node (libigl ``signed_distance``; fcpw if installed), with the
  largest difference between the grid's nodes and libigl's exact signed distance.

Medians of ``--repeats`` runs; ratios against the sphere formula. Single process; the
machine is shared, so the 1-minute load is printed first.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np
import trimesh
from numba import njit

from portopt_core.case import sdf

#: Per-step time of the whole compiled control step with two sphere organs [µs]
#: (docs/performance.md, bench_simulation.py), to put the extra cost in proportion.
STEP_US = 46.0
N_POINTS = 34
N_STEPS = 2000  # distinct tool poses per timed run


def kidney(rows: int, cols: int, centre: np.ndarray) -> trimesh.Trimesh:
    """A bean 11 × 6 × 5 cm: an ellipsoid bent along y (non-convex), ~2·rows·cols faces."""
    m = trimesh.creation.uv_sphere(radius=1.0, count=[rows, cols])
    x, y, z = (m.vertices * [0.055, 0.03, 0.025]).T
    y = y + 0.025 * (1.0 - (x / 0.055) ** 2)
    out = trimesh.Trimesh(np.c_[x, y, z] + centre, m.faces)
    out.merge_vertices()
    assert out.is_watertight and out.volume > 0
    return out


def tool_paths(centres: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N_STEPS, 34, 3) [m]: a 30 cm tool line sweeping slowly between and near the two
    organs (neighbouring steps touch neighbouring grid cells, as in a simulation)."""
    mid = centres.mean(axis=0)
    s = np.linspace(-0.15, 0.15, N_POINTS)
    P = np.empty((N_STEPS, N_POINTS, 3))
    for t in range(N_STEPS):
        phase = 2 * np.pi * t / N_STEPS
        base = mid + np.array([0.03 * np.sin(phase), 0.02 * np.cos(phase), 0.04])
        axis = np.array([np.cos(0.3 * phase), np.sin(0.3 * phase), 0.3])
        P[t] = base + s[:, None] * axis / np.linalg.norm(axis)
    return P + rng.normal(scale=1e-5, size=P.shape)


@njit(cache=True)
def steps_spheres(P, centres, radii, k1, k2, v):
    """Level 3's per-organ nearest point and v_rep with sphere organs, every step."""
    acc = 0.0
    for t in range(P.shape[0]):
        for k in range(centres.shape[0]):
            i_best, dd_best = 0, np.inf
            cx, cy, cz = centres[k, 0], centres[k, 1], centres[k, 2]
            for i in range(P.shape[1]):
                dd = (P[t, i, 0] - cx) ** 2 + (P[t, i, 1] - cy) ** 2 + (P[t, i, 2] - cz) ** 2
                if dd < dd_best:
                    dd_best, i_best = dd, i
            nrm = np.sqrt(dd_best)
            f = k1 * np.exp(-k2 * dd_best / radii[k] ** 2) / nrm
            v[k, 0] = f * (P[t, i_best, 0] - cx)
            v[k, 1] = f * (P[t, i_best, 1] - cy)
            v[k, 2] = f * (P[t, i_best, 2] - cz)
            acc += v[k, 0]
    return acc


@njit(cache=True)
def steps_grids(P, meta, data, delta, k1, k2, v):
    """The same with mesh organs: smallest sdf over the points, v_rep along its ∇sdf."""
    acc = 0.0
    sd = np.empty(4)
    for t in range(P.shape[0]):
        for k in range(meta.shape[0]):
            s_best, gx, gy, gz = np.inf, 0.0, 0.0, 0.0
            for i in range(P.shape[1]):
                sdf.sample_packed(meta, data, k, P[t, i, 0], P[t, i, 1], P[t, i, 2], sd)
                if sd[0] < s_best:
                    s_best, gx, gy, gz = sd[0], sd[1], sd[2], sd[3]
            rho = s_best + delta[k]
            f = k1 * np.exp(-k2 * rho * rho / delta[k] ** 2)
            v[k, 0], v[k, 1], v[k, 2] = f * gx, f * gy, f * gz
            acc += v[k, 0]
    return acc


def median_us_per_step(fn, repeats: int, *args) -> float:
    fn(*args)  # compile / load
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args)
        runs.append((time.perf_counter() - t0) / N_STEPS * 1e6)
    return statistics.median(runs)


def coal_model(m: trimesh.Trimesh):
    import coal

    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(m.faces), len(m.vertices))
    bvh.addVertices(np.asarray(m.vertices, dtype=np.float64))
    bvh.addTriangles(np.asarray(m.faces, dtype=np.int64))
    bvh.endModel()
    return bvh


def coal_us(meshes: list[trimesh.Trimesh], P: np.ndarray, repeats: int) -> tuple[float, float]:
    """(µs per query, µs per step of 2 × 34 queries), median over repeats of 200 steps."""
    import coal

    point = coal.Sphere(1e-6)
    models = [coal_model(m) for m in meshes]  # kept alive: ComputeDistance holds pointers
    fns = [coal.ComputeDistance(bvh, point) for bvh in models]
    ident = coal.Transform3s()
    tfs = [coal.Transform3s(np.eye(3), p.copy()) for p in P[:200].reshape(-1, 3)]
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    runs = []
    for _ in range(max(3, repeats // 3)):
        t0 = time.perf_counter()
        for f in fns:
            for tf in tfs:
                res.clear()
                f(ident, tf, req, res)
        runs.append((time.perf_counter() - t0) / 200 * 1e6)
    step = statistics.median(runs)
    return step / (len(meshes) * N_POINTS), step


def prep_times(m: trimesh.Trimesh, repeats: int) -> tuple[float, float, sdf.SdfGrid]:
    """(cold s, cache hit s, grid): medians; the cache in a fresh temporary folder."""
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    sdf.build_sdf_grid(V, F, cache=False)  # numba's compiled code loaded once
    cold = []
    for _ in range(max(3, repeats // 5)):
        t0 = time.perf_counter()
        grid = sdf.build_sdf_grid(V, F, cache=False)
        cold.append(time.perf_counter() - t0)
    old = os.environ.get(sdf.CACHE_ENV)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ[sdf.CACHE_ENV] = tmp
        try:
            sdf.build_sdf_grid(V, F)  # writes the entry
            hit = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                sdf.build_sdf_grid(V, F)
                hit.append(time.perf_counter() - t0)
        finally:
            if old is None:
                os.environ.pop(sdf.CACHE_ENV, None)
            else:
                os.environ[sdf.CACHE_ENV] = old
    return statistics.median(cold), statistics.median(hit), grid


def exact_alternatives(m: trimesh.Trimesh, grid: sdf.SdfGrid) -> dict[str, float | str]:
    """Seconds for an exact query at every node (one run each), and the grid's largest
    node error against libigl's exact signed distance [m]."""
    import igl

    axes = [grid.origin_m[k] + np.arange(grid.shape[k]) * grid.spacing_m for k in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    V, F = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    t0 = time.perf_counter()
    S, _, _, _ = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER)
    out: dict[str, float | str] = {"libigl_s": time.perf_counter() - t0}
    out["max_node_error_m"] = float(np.abs(grid.data.reshape(-1, 4)[:, 0] - S).max())
    try:
        import fcpw
    except ImportError:
        out["fcpw_s"] = "not installed"
        return out
    scene = fcpw.scene_3D()
    scene.set_object_count(1)
    scene.set_object_vertices(np.asfortranarray(V, dtype=np.float32), 0)
    scene.set_object_triangles(np.asfortranarray(F, dtype=np.int32), 0)
    t0 = time.perf_counter()
    scene.build(fcpw.aggregate_type.bvh_surface_area, True)
    hits = fcpw.interaction_3D_list()
    Pf = np.asfortranarray(P, dtype=np.float32)
    scene.find_closest_points(Pf, np.full(len(P), np.inf, dtype=np.float32), hits)
    out["fcpw_s"] = time.perf_counter() - t0  # unsigned, float32, no sign or gradient yet
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--skip-exact", action="store_true", help="skip the exact-query timings")
    args = ap.parse_args()
    print(f"1-minute load at start: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    rng = np.random.default_rng(10)
    centres = np.array([[0.0, -0.09, 0.0], [0.0, 0.09, 0.0]])
    radii = np.array([0.05, 0.05])  # the spheres' δ; also the meshes' δ
    k1, k2 = 20.0, 5.0
    P = tool_paths(centres, rng)
    v = np.zeros((2, 3))
    t_sph = median_us_per_step(steps_spheres, args.repeats, P, centres, radii, k1, k2, v)
    print(f"\nper step, 34 points x 2 organs (medians of {args.repeats} x {N_STEPS} steps)")
    print(f"  spheres (closed form)          {t_sph:8.3f} us   1.00")
    for rows, cols in ((45, 56), (100, 125)):
        meshes = [kidney(rows, cols, c) for c in centres]
        n_faces = len(meshes[0].faces)
        print(f"\n--- kidney mesh, {n_faces} faces")
        cold, hit, grid = prep_times(meshes[0], args.repeats)
        grids = [grid, sdf.build_sdf_grid(meshes[1].vertices, meshes[1].faces, cache=False)]
        meta, data = sdf.pack_grids(grids)
        t_grid = median_us_per_step(steps_grids, args.repeats, P, meta, data, radii, k1, k2, v)
        # Worst case for the memory caches: every step anywhere in the two boxes.
        lo = np.minimum(grids[0].origin_m, grids[1].origin_m)
        hi = np.maximum(grids[0].upper_m, grids[1].upper_m)
        Pr = rng.uniform(lo, hi, P.shape)
        t_rand = median_us_per_step(steps_grids, args.repeats, Pr, meta, data, radii, k1, k2, v)
        q_coal, s_coal = coal_us(meshes, P, args.repeats)
        print(f"  grid {grid.shape} nodes, spacing {grid.spacing_m * 1e3:.2f} mm, "
              f"{2 * grid.data.nbytes / 2**20:.1f} MiB for the two")  # fmt: skip
        print(f"  grids, moving tool             {t_grid:8.3f} us  {t_grid / t_sph:5.2f}"
              f"   step {STEP_US:.0f} -> {STEP_US + t_grid - t_sph:.1f} us "
              f"({(STEP_US + t_grid - t_sph) / STEP_US:.3f}x)")  # fmt: skip
        print(f"  grids, random points           {t_rand:8.3f} us  {t_rand / t_sph:5.2f}"
              f"   step x{(STEP_US + t_rand - t_sph) / STEP_US:.3f}")  # fmt: skip
        print(f"  coal BVH, 68 queries (Python)  {s_coal:8.1f} us  {s_coal / t_sph:5.0f}"
              f"   {q_coal:.2f} us a query, unsigned")  # fmt: skip
        print(f"  prepare one grid: cold {cold:.3f} s, cache hit {hit * 1e3:.1f} ms "
              f"({cold / hit:.0f}x)")  # fmt: skip
        if not args.skip_exact:
            ex = exact_alternatives(meshes[0], grid)
            fc = ex["fcpw_s"]
            fc_txt = f"{fc:.2f} s" if isinstance(fc, float) else fc
            print(f"  exact query at every node: libigl {ex['libigl_s']:.2f} s, "
                  f"fcpw (2 threads, unsigned) {fc_txt}; grid nodes vs libigl: max "
                  f"{ex['max_node_error_m']:.1e} m")  # fmt: skip


if __name__ == "__main__":
    main()
