"""An exception in a worker before any port's simulation runs (the case's Simulator
cannot be built) is a search fault: every port of the batch is marked with the cause,
counted in ``stats.faults``, and the cause is logged once with the worker's traceback,
however many batches fail the same way (issue 18 §6: "never a quiet infeasible").

The failure is real: a ``portopt.scene/2`` case whose skin file is replaced after the
scene was loaded. The search's own process holds the loaded case; its spawned worker
reads the case document again and refuses the changed file by its sha256 (SceneError).
(A port whose own simulation raises, ``PORTOPT_FAULT=raise``, is tests/test_faults.py's.)
"""

from __future__ import annotations

import json
import re

import numpy as np
import trimesh

from portopt_core.case.io import default_scene, load_scene
from portopt_core.search import run_search


def _cylinder_case(folder):
    s = default_scene()
    t = s.torso
    cyl = trimesh.creation.cylinder(radius=t.radius_m, height=t.length_m, sections=64)
    M = np.eye(4)
    M[:3, :3] = np.column_stack(
        [t.alpha_zero_direction, np.cross(t.axis, t.alpha_zero_direction), t.axis]
    )
    M[:3, 3] = t.center_m
    cyl.apply_transform(M)
    cyl.export(folder / "skin.stl")
    doc = s.to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["skin"] = {"mesh": "skin.stl", "units": "m"}
    doc["region"] = {"z_min_m": 0.0, "z_max_m": 0.0, "z_step_m": 0.05, "alpha_min_deg": 120.0,
                     "alpha_max_deg": 135.0, "alpha_step_deg": 5.0}  # fmt: skip
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder / "scene.json"


def test_a_case_its_workers_cannot_build_is_a_fault_logged_once(tmp_path, capfd):
    scene = load_scene(_cylinder_case(tmp_path))
    # The skin file changes under the search (another, valid, mesh).
    trimesh.creation.cylinder(radius=0.3, height=0.8, sections=32).export(tmp_path / "skin.stl")
    capfd.readouterr()
    res = run_search(scene, resilience=False, workers=1)
    err = capfd.readouterr().err
    st = res.stats
    assert st["grid_ports"] == 4 and st["faults"] == 4 and st["feasible_ports"] == 0, st
    for p in res.ports:
        assert p["fault"] == "simulation_error" and p["metrics"] is None, p
        assert p["reason"].startswith(
            "simulation error: SceneError: skin.mesh skin.stl has changed since the scene "
            "was written"
        ), p["reason"]
        assert "\n" not in p["reason"]
    # Logged once, with the worker's traceback and the cause (before: not at all).
    said = re.findall(r"portopt: a batch of \d+ port\(s\) \(.*?\) failed before its", err)
    assert len(said) == 1, err
    assert err.count("Traceback (most recent call last)") == 1, err
    assert "_simulator_for" in err and "has changed since the scene was written" in err, err
