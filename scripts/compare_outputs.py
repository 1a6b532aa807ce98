"""Produce every CLI output of a portopt source tree, or compare two such output folders.

Run from any folder, with the checkout's venv active (numpy and nibabel are needed to
write the synthetic segmentation; the tree's own ``portopt_core`` is what runs)::

    python scripts/compare_outputs.py TREE OUT        # produce: TREE's CLI writes into OUT
    python scripts/compare_outputs.py --compare A B   # compare two produced folders

Produce runs ``python -m portopt_core.cli ...`` with ``PYTHONPATH=TREE`` and the current
directory inside ``OUT`` (so every path on a command line, and any path a command writes
back, is relative), for three cases, each in its own folder of ``OUT``:

* ``default``: ``scene --default`` (the shipped case), ``scene --check`` of it, and a
  search with no ``--scene`` (the shipped case);
* ``phantom``: ``scene --example mesh-phantom`` (TREE's assets/scenes/mesh-phantom/, copied
  as shipped) and a search of its ``scene.json``;
* ``imported``: a synthetic label volume written with the helpers of TREE's
  tests/test_imaging.py (``_grid``, ``_save_folder`` / ``_phantom``, ``BLOBS``; nibabel,
  8 mm voxels: a body, two kidneys, a liver and a tumour blob), then
  ``import segmentation ... --tumor tumour`` and a search of the imported case.

For each case: ``search`` over a small region (2-6 ports, with resilience, ``--workers 1``)
-> search.json; ``table`` of it -> table.md; ``export`` of its best port -> port.json and
``--format slicer`` -> port.mrk.json; ``simulate`` of that port -> trajectory.json (export
writes no trajectory; simulate is the command that does); ``report`` -> report.html;
``scene --check`` (its printed line) and ``scene --check --out`` (the scene as read). Each
command's stdout and stderr are kept (``*.stdout`` / ``*.stderr``, when not empty) and
commands.txt lists every command with its exit status. Only the CLI is used, so the
script works for a tree from before and after the package reorganisation alike.

The environment is made the same for every tree: a fresh grid cache (PORTOPT_CACHE_DIR in
a temporary folder, so no tree reads distance grids another tree built), one BLAS/OpenMP
thread, PYTHONHASHSEED=0, no PORTOPT_* test or fault variables. A warm-up ``simulate`` of
the phantom in a scratch folder compiles numba's kernels first (about a minute of CPU in a
new tree), so no output says "compiling the controller (first run only)".

Compare walks both folders and prints, per file, "identical" (byte for byte),
"identical after masking" (with the masks that applied and how often) or the first
differing lines. Only values that change from run to run are masked (MASKS, each scoped
to the files it can occur in), nothing else:

* JSON ``"wall_s"`` (search stats, simulate's trajectory.json) and ``"first_result_s"``
  (search stats): the only ``*_s`` keys that are measured durations
  (``time.perf_counter()``); every other ``*_s`` key (``dt_s``, ``insert_s``, ``orient_s``,
  ``cut_s``, ``home_s``, ``ready_s``, ``t_s``) is a simulated time fixed by the scene or
  the controller and is compared as is;
* that ``wall_s`` where it is printed: table.md's "N simulations in X s on", the
  report's "Search run ... control steps, X s on", search.stderr's "..., X s on N
  workers"; the report's rendering time in its footer ("Made by portopt V in X s.");
  and the times the CLI prints as it ends: simulate.stderr "(X s); wrote",
  report.stderr "(N MB, X s)", import.stdout "(...; X s)";
* UTC timestamps (``datetime.now(timezone.utc)``: export's ``"created"``, the report's
  "Report date" and footer);
* absolute paths of this run (the tree, the output folder, the scratch folder; read
  from each folder's _run_info.json, which holds only those paths and is not compared):
  a search document and the report name the meshes of a case by absolute path;
* in .html only: the uuid4 element ids plotly gives each figure's div.

Exit status: 0 when every file is identical (after masking), 1 otherwise, 2 bad usage.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The small search regions: (z_min, z_max, z_step) [m], (alpha_min, alpha_max, step) [deg].
REGIONS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "default": ((0.05, 0.10, 0.05), (100.0, 110.0, 5.0)),  # 6 ports, the resilient optimum's
    "phantom": ((0.0, 0.05, 0.05), (120.0, 125.0, 5.0)),  # 4 ports round its optimum
    "imported": ((0.0, 0.0, 0.05), (105.0, 115.0, 5.0)),  # 3 ports, as tests/test_imaging
}
#: Names the helpers are taken by from the tree's tests/test_imaging.py.
HELPERS = ("BLOBS", "BODY_SEMI_MM", "_grid", "_phantom", "_save_folder")
VOXEL_MM = 8.0  # the tests' small_folder spacing
RUN_INFO = "_run_info.json"
#: Environment variables that change what portopt does (test seams, stores, caches).
DROP_ENV = (
    "PORTOPT_TESTING",
    "PORTOPT_FAULT",
    "PORTOPT_STORE",
    "PORTOPT_DEBUG",
    "PORTOPT_CACHE_DIR",
    "NUMBA_CACHE_DIR",
    "NUMBA_DISABLE_JIT",
    "PYTHONPATH",
)


# --- produce ----------------------------------------------------------------------------


@dataclass
class Runner:
    """Runs the tree's CLI with cwd inside the output folder and logs every command."""

    tree: Path
    out: Path
    env: dict[str, str]
    log: list[str]

    def cli(self, case: str, step: str, *argv: str, stdout_name: str | None = None) -> int:
        """``python -m portopt_core.cli argv`` in OUT/case; stdout to ``stdout_name``
        (default ``step.stdout``), stderr to ``step.stderr`` (an empty one is not written)."""
        cwd = self.out / case
        cwd.mkdir(parents=True, exist_ok=True)
        proc = subprocess.run(
            [sys.executable, "-m", "portopt_core.cli", *argv],
            cwd=cwd,
            env=self.env,
            capture_output=True,
            check=False,
        )
        for name, data in (
            (stdout_name or f"{step}.stdout", proc.stdout),
            (f"{step}.stderr", proc.stderr),
        ):
            if data:
                (cwd / name).write_bytes(data)
        self.log.append(f"[{case}] {step}: portopt {' '.join(argv)} -> exit {proc.returncode}")
        print(self.log[-1], flush=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stderr.decode(errors="replace"))
        return proc.returncode


def _environment(tree: Path, cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in DROP_ENV}
    env.update(
        PYTHONPATH=str(tree),
        PORTOPT_CACHE_DIR=str(cache),
        PYTHONHASHSEED="0",
        OMP_NUM_THREADS="1",
        OPENBLAS_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        PYTHONDONTWRITEBYTECODE="1",
    )
    return env


def _check_tree_is_used(tree: Path, env: dict[str, str], cwd: Path) -> None:
    """Fail unless ``import portopt_core`` with this environment loads TREE's copy."""
    code = "import portopt_core, sys; sys.stdout.write(portopt_core.__file__)"
    got = subprocess.run(
        [sys.executable, "-c", code],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    if not Path(got).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(f"error: portopt_core comes from {got}, not from {tree}")


def _test_helpers(tree: Path) -> dict[str, Any]:
    """BLOBS, BODY_SEMI_MM, _grid, _phantom and _save_folder of TREE's tests/test_imaging.py,
    taken from its source (importing the module would import that tree's portopt_core)."""
    import nibabel as nib
    import numpy as np

    path = tree / "tests" / "test_imaging.py"
    module = ast.parse(path.read_text(), filename=str(path))
    keep: list[ast.stmt] = []
    found: set[str] = set()
    for node in module.body:
        if isinstance(node, ast.FunctionDef) and node.name in HELPERS:
            keep.append(node)
            found.add(node.name)
        elif isinstance(node, ast.Assign):
            names = {t.id for t in node.targets if isinstance(t, ast.Name)} & set(HELPERS)
            if names:
                keep.append(node)
                found |= names
    if found != set(HELPERS):
        raise SystemExit(f"error: {path} lacks {sorted(set(HELPERS) - found)}")
    ns: dict[str, Any] = {"np": np, "nib": nib, "Path": Path}
    code = compile(ast.Module(body=keep, type_ignores=[]), str(path), "exec", dont_inherit=True)
    exec(code, ns)  # noqa: S102 - the tree's own test helpers, by name
    return ns


def _best(case_dir: Path) -> tuple[float, float]:
    """The search's best port (resilient, else plain, else its first port): (z, alpha)."""
    doc = json.loads((case_dir / "search.json").read_text())
    port = doc.get("best") or doc.get("best_plain") or doc["ports"][0]
    return float(port["z_m"]), float(port["alpha_deg"])


def _outputs_of_search(run: Runner, case: str, scene: str | None) -> None:
    """search -> search.json, then table, export (portopt, slicer), simulate, report."""
    (z0, z1, dz), (a0, a1, da) = REGIONS[case]
    region = [
        *("--z-min", f"{z0:g}", "--z-max", f"{z1:g}", "--z-step", f"{dz:g}"),
        *("--alpha-min", f"{a0:g}", "--alpha-max", f"{a1:g}", "--alpha-step", f"{da:g}"),
    ]
    scene_arg = [] if scene is None else ["--scene", scene]
    rc = run.cli(
        case,
        "search",
        "search",
        *scene_arg,
        *region,
        "--workers",
        "1",
        "--quiet",
        "--out",
        "search.json",
    )
    if rc != 0:
        return
    run.cli(case, "table", "table", "--run", "search.json", stdout_name="table.md")
    run.cli(case, "export", "export", "--run", "search.json", "--out", "port.json")
    run.cli(
        case,
        "export_slicer",
        "export",
        "--run",
        "search.json",
        "--format",
        "slicer",
        "--out",
        "port.mrk.json",
    )
    z, alpha = _best(run.out / case)
    run.cli(
        case,
        "simulate",
        "simulate",
        *scene_arg,
        "--z",
        repr(z),
        "--alpha",
        repr(alpha),
        "--out",
        "trajectory.json",
    )
    run.cli(case, "report", "report", "--run", "search.json", "--out", "report.html")


def _same_as_assets(case: Path, tree: Path) -> str:
    """Whether the written example is TREE's assets/scenes/mesh-phantom/, byte for byte."""
    shipped = tree / "assets" / "scenes" / "mesh-phantom"
    names = sorted(p.name for p in shipped.iterdir() if p.is_file())
    same = names == sorted(p.name for p in case.iterdir()) and all(
        (case / n).read_bytes() == (shipped / n).read_bytes() for n in names
    )
    verdict = "identical to" if same else "DIFFERS from"
    return (
        f"[phantom] case/ ({len(names)} files) is {verdict} the tree's assets/scenes/mesh-phantom/"
    )


def _check_scene(run: Runner, case: str, scene: str) -> None:
    run.cli(case, "scene_check", "scene", "--check", scene)
    run.cli(case, "scene_check_out", "scene", "--check", scene, "--out", "scene_as_read.json")


def produce(tree: Path, out: Path) -> int:
    """Write every output of TREE's CLI for the three cases into OUT (new or empty)."""
    tree, out = tree.resolve(), out.resolve()
    if not (tree / "portopt_core").is_dir():
        raise SystemExit(f"error: {tree} has no portopt_core/")
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"error: {out} is not empty")
    out.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="portopt-compare-"))
    cache = scratch / "cache"
    try:
        env = _environment(tree, cache)
        _check_tree_is_used(tree, env, scratch)
        (out / RUN_INFO).write_text(
            json.dumps({"tree": str(tree), "out": str(out), "scratch": str(scratch)}, indent=1)
        )
        run = Runner(tree, scratch, env, [])
        # Warm-up outside OUT: numba compiles (or loads) the kernels, mesh ones included.
        run.cli("warmup", "example", "scene", "--example", "mesh-phantom", "--out", "phantom")
        run.cli(
            "warmup",
            "simulate",
            "simulate",
            "--scene",
            "phantom/scene.json",
            "--z",
            "0",
            "--alpha",
            "120",
            "--out",
            "warmup.json",
        )
        run.out, run.log = out, []

        # 1. The default case: the shipped scene, the search with no --scene.
        run.cli("default", "scene_default", "scene", "--default", stdout_name="scene.json")
        _check_scene(run, "default", "scene.json")
        _outputs_of_search(run, "default", None)

        # 2. The mesh phantom, as `scene --example mesh-phantom` writes it.
        run.cli("phantom", "example", "scene", "--example", "mesh-phantom", "--out", "case")
        run.log.append(_same_as_assets(out / "phantom" / "case", tree))
        print(run.log[-1])
        _check_scene(run, "phantom", "case/scene.json")
        _outputs_of_search(run, "phantom", "case/scene.json")

        # 3. An imported case: the tests' synthetic segmentation (a TotalSegmentator folder).
        h = _test_helpers(tree)
        A, shape = h["_grid"](VOXEL_MM)
        h["_save_folder"](out / "imported" / "segmentation", A, shape)
        run.cli(
            "imported",
            "import",
            "import",
            "segmentation",
            "segmentation",
            "--tumor",
            "tumour",
            "--out",
            "case",
        )
        _check_scene(run, "imported", "case/scene.json")
        _outputs_of_search(run, "imported", "case/scene.json")

        (out / "commands.txt").write_text("\n".join(run.log) + "\n")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    failed = [line for line in run.log if "-> exit" in line and not line.endswith("exit 0")]
    print(f"wrote {out} ({len(run.log)} commands, {len(failed)} failed)")
    return 1 if failed else 0


# --- compare ----------------------------------------------------------------------------

_NUM = r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?"
_UUID = r"[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}"


@dataclass(frozen=True)
class Mask:
    """One volatile value: ``pattern`` replaced by ``repl`` in files ``applies`` accepts."""

    name: str
    pattern: str
    repl: str
    applies: Callable[[str], bool]


def _ends(*suffixes: str) -> Callable[[str], bool]:
    """Files whose name ends with one of ``suffixes``."""
    return lambda name: name.endswith(suffixes)


#: Every mask, and only these (the module docstring says why each value is volatile).
MASKS = (
    # search's stats and simulate's document: time.perf_counter() differences.
    Mask("wall_s (JSON)", rf'("wall_s": ){_NUM}', r"\1<duration>", _ends(".json")),
    Mask(
        "first_result_s (JSON)",
        rf'("first_result_s": )(?:{_NUM}|null)',
        r"\1<duration>",
        _ends(".json"),
    ),
    # The same wall_s where it is printed (table, the report's "Search run", search's line).
    Mask(
        "wall_s in table", rf"(simulations in ){_NUM}( s on )", r"\1<duration>\2", _ends("table.md")
    ),
    Mask(
        "wall_s in report", rf"(control steps, ){_NUM}( s on )", r"\1<duration>\2", _ends(".html")
    ),
    Mask(
        "wall_s in search stderr",
        rf"(skipped \(not needed\), ){_NUM}( s on )",
        r"\1<duration>\2",
        _ends("search.stderr"),
    ),
    # The report's own rendering time (perf_counter), in its footer.
    Mask(
        "duration in report footer",
        rf"(<footer>Made by portopt [^<]*? in ){_NUM}( s\. )",
        r"\1<duration>\2",
        _ends(".html"),
    ),
    # Durations the CLI measures and prints: simulate's wall_s, report's and import's time.
    Mask(
        "duration in simulate stderr",
        rf"\({_NUM} s\); wrote ",
        "(<duration> s); wrote ",
        _ends("simulate.stderr"),
    ),
    Mask(
        "duration in report stderr",
        rf"( MB, ){_NUM}( s\))",
        r"\1<duration>\2",
        _ends("report.stderr"),
    ),
    Mask(
        "duration in import stdout",
        rf"(; ){_NUM}( s\))$",
        r"\1<duration>\2",
        _ends("import.stdout"),
    ),
    # datetime.now(timezone.utc).isoformat(timespec="seconds"): export's and search's
    # "created", the report's dates (plotly.js's own constant 2000-01-01T00:00:00 has no
    # offset and is not touched).
    Mask(
        "UTC timestamp",
        r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00",
        "<timestamp>",
        _ends(".json", ".html"),
    ),
    # plotly's to_html gives each figure's div a fresh uuid4 (div id, newPlot, getElementById).
    Mask("plotly element id", _UUID, "<plotly-id>", _ends(".html")),
)


def _run_paths(folder: Path) -> dict[str, str]:
    info = json.loads((folder / RUN_INFO).read_text())
    return {f"<{k}>": str(v) for k, v in info.items()}


def _mask(name: str, text: str, paths: dict[str, str]) -> tuple[str, dict[str, int]]:
    counts: dict[str, int] = {}
    for tag, path in sorted(paths.items(), key=lambda kv: -len(kv[1])):  # longest first
        n = text.count(path)
        if n:
            text = text.replace(path, tag)
            counts[f"path {tag}"] = n
    for m in MASKS:
        if m.applies(name):
            text, n = re.subn(m.pattern, m.repl, text, flags=re.MULTILINE)
            if n:
                counts[m.name] = n
    return text, counts


def _first_difference(a: str, b: str, context: int = 2, width: int = 160) -> list[str]:
    """The first differing line of two texts with a little context (long lines are cut
    round the first differing character)."""
    la, lb = a.splitlines(), b.splitlines()
    i = next((k for k in range(min(len(la), len(lb))) if la[k] != lb[k]), min(len(la), len(lb)))
    out = [f"    first difference at line {i + 1} (A has {len(la)} lines, B {len(lb)})"]

    def cut(s: str, col: int) -> str:
        if len(s) <= width:
            return s
        lo = max(0, col - width // 2)
        return ("…" if lo else "") + s[lo : lo + width] + ("…" if lo + width < len(s) else "")

    for k in range(max(0, i - context), i):
        out.append(f"      {k + 1:6d}   {cut(la[k], 0)}")
    for k in range(i, min(i + 1 + context, max(len(la), len(lb)))):
        sa = la[k] if k < len(la) else "<no line>"
        sb = lb[k] if k < len(lb) else "<no line>"
        if sa == sb:
            out.append(f"      {k + 1:6d}   {cut(sa, 0)}")
            continue
        col = next(
            (c for c in range(min(len(sa), len(sb))) if sa[c] != sb[c]), min(len(sa), len(sb))
        )
        out.append(f"    A {k + 1:6d}   {cut(sa, col)}")
        out.append(f"    B {k + 1:6d}   {cut(sb, col)}")
    return out


def compare(a: Path, b: Path) -> int:
    """Print, for every file of A and B, identical / identical after masking / the first
    differing lines. 0 when all are identical (after masking)."""
    paths_a, paths_b = _run_paths(a), _run_paths(b)
    files = sorted(
        {p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()}
        | {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()}
    )
    files.remove(RUN_INFO)
    different = 0
    for name in files:
        fa, fb = a / name, b / name
        if not fa.is_file() or not fb.is_file():
            print(f"{name}: only in {'A' if fa.is_file() else 'B'}")
            different += 1
            continue
        ba, bb = fa.read_bytes(), fb.read_bytes()
        if ba == bb:
            print(f"{name}: identical ({len(ba)} bytes)")
            continue
        try:
            ta, tb = ba.decode(), bb.decode()
        except UnicodeDecodeError:
            at = next(
                (k for k in range(min(len(ba), len(bb))) if ba[k] != bb[k]), min(len(ba), len(bb))
            )
            print(f"{name}: DIFFERENT (binary; {len(ba)} / {len(bb)} bytes, first at byte {at})")
            different += 1
            continue
        ma, ca = _mask(name, ta, paths_a)
        mb, cb = _mask(name, tb, paths_b)
        if ma == mb:
            used = ", ".join(f"{k} ×{v}" for k, v in sorted((ca | cb).items()))
            print(f"{name}: identical after masking ({used})")
            continue
        different += 1
        print(f"{name}: DIFFERENT")
        print("\n".join(_first_difference(ma, mb)))
    print(f"{len(files)} files compared, {len(files) - different} identical, {different} differ")
    return 1 if different else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("tree", nargs="?", type=Path, help="source tree with portopt_core/")
    p.add_argument("out", nargs="?", type=Path, help="output folder (new or empty)")
    p.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"), help="compare folders")
    args = p.parse_args(argv)
    if args.compare:
        if args.tree or args.out:
            p.error("--compare takes no TREE OUT")
        return compare(*args.compare)
    if not (args.tree and args.out):
        p.error("give TREE OUT, or --compare A B")
    return produce(args.tree, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
