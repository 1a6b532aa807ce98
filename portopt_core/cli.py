"""The ``portopt`` command line: scene, search, simulate, export, table, report, serve.

Exit status: 0 done; 2 bad input (one ``error:`` line on stderr naming the field or
flag, no traceback); 1 an internal failure; 130 interrupted (partial results kept).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from . import __version__
from .errors import InputError, PortOptError, SceneError
from .signals import StopRequest, exit_now, leave_now, signal_name

FLAG_OF_FIELD = {
    "region.z_min_m": "--z-min",
    "region.z_max_m": "--z-max",
    "region.z_step_m": "--z-step",
    "region.alpha_min_deg": "--alpha-min",
    "region.alpha_max_deg": "--alpha-max",
    "region.alpha_step_deg": "--alpha-step",
    "robot.base_grid.dx_m": "--base-dx",
    "robot.base_grid.dy_m": "--base-dy",
    "robot.base_grid.dyaw_deg": "--base-dyaw",
}


class _Parser(argparse.ArgumentParser):
    """argparse with the contract's one-line errors (exit 2, no usage dump). A
    subcommand's parser refuses an unknown flag itself, before argparse's checks of the
    required ones, with the nearest flag it has ("did you mean --out?") and its own help
    (``portopt search --help``, not ``portopt --help``)."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"error: {_one_line(message)} (see: {self.prog} --help)\n")
        raise SystemExit(2)

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        if self._subparsers is None and args is not None:  # a subcommand's own parser
            self._check_flags(list(args))
        return super().parse_known_args(args, namespace)

    def _check_flags(self, args: list[str]) -> None:
        import difflib

        known = [s for a in self._actions for s in a.option_strings]
        for tok in args:
            if tok == "--":
                return
            if not tok.startswith("--"):
                continue
            name = tok.split("=", 1)[0]
            if name in known or any(k.startswith(name) for k in known):
                continue  # a flag, or an abbreviation argparse resolves (or calls ambiguous)
            hint = difflib.get_close_matches(name, known, n=1, cutoff=0.5)
            self.error(
                f"unrecognized argument {name}" + (f"; did you mean {hint[0]}?" if hint else "")
            )


def _one_line(message: str) -> str:
    """``message`` on one printable line: a file name or key taken from the user may hold a
    newline or a terminal escape, and the contract is one ``error:`` line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in message)


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _port_number(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="portopt",
        description="Optimal insertion point (RCM) planning for "
        "robot-assisted keyhole surgery (KUKA LBR iiwa + Micro-IGES).",
    )
    p.add_argument("--version", action="version", version=f"portopt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sc = sub.add_parser("scene", help="print or check a scene JSON, or write an example case")
    g = sc.add_mutually_exclusive_group(required=True)
    g.add_argument("--default", action="store_true", help="print the default scene")
    g.add_argument("--check", metavar="FILE", help="validate a scene file")
    g.add_argument(
        "--example",
        metavar="NAME",
        help=f"write the shipped case NAME ({', '.join(EXAMPLES)}) as --out DIR/scene.json "
        "and its mesh files",
    )
    sc.add_argument(
        "--out", metavar="FILE", help="write to FILE instead of stdout (with --example: a folder)"
    )

    se = sub.add_parser("search", help="grid + resilience search over the permitted region")
    se.add_argument("--scene", metavar="FILE", help="scene JSON (default: the shipped case)")
    for flag, unit in (
        ("--z-min", "M"),
        ("--z-max", "M"),
        ("--z-step", "M"),
        ("--alpha-min", "DEG"),
        ("--alpha-max", "DEG"),
        ("--alpha-step", "DEG"),
    ):
        se.add_argument(flag, type=_finite, metavar=unit, help="override the scene's region")
    for flag, what in (
        ("--base-dx", "along the world's x [m]"),
        ("--base-dy", "along the world's y [m]"),
        ("--base-dyaw", "turned about the vertical [deg]"),
    ):
        se.add_argument(
            flag, type=_finite, nargs=3, metavar=("MIN", "MAX", "STEP"),
            help=f"search candidate robot bases too: the scene's base moved {what} by "
            "MIN..MAX in STEPs (sets robot.base_grid)",
        )  # fmt: skip
    se.add_argument("--no-resilience", action="store_true", help="skip the 12-neighbour check")
    se.add_argument(
        "--refine",
        action="store_true",
        help="after the grid, score a 1 cm / 1 deg lattice round the best resilient ports "
        "(reusing every simulation) and report best_refined",
    )
    se.add_argument(
        "--exhaustive",
        action="store_true",
        help="simulate every neighbour, also those no answer depends on (the check of the "
        "default shortcut: same F, F*, best and table)",
    )
    se.add_argument("--avoidance", action="store_true", help=AVOIDANCE_HELP)
    se.add_argument(
        "--workers", type=_positive_int, metavar="N", help="processes (default: all cores)"
    )
    se.add_argument("--dask", metavar="ADDRESS", help="run on a dask.distributed scheduler")
    se.add_argument("--store", metavar="FILE.db", help="SQLite store: reuse earlier simulations")
    se.add_argument("--out", metavar="FILE.json", required=True, help="search result JSON")
    se.add_argument("--quiet", action="store_true", help="no progress bar")

    si = sub.add_parser("simulate", help="simulate one port and write its trajectory")
    si.add_argument(
        "--z", type=_finite, required=True, metavar="M", help="along the torso axis [m]"
    )
    si.add_argument(
        "--alpha", type=_finite, required=True, metavar="DEG", help="round the axis [deg]"
    )
    si.add_argument("--scene", metavar="FILE")
    si.add_argument("--avoidance", action="store_true", help=AVOIDANCE_HELP)
    si.add_argument("--out", metavar="FILE.json", required=True)

    ex = sub.add_parser(
        "export", help="write one port of a search (portopt.port/1 JSON, or 3D Slicer markups)"
    )
    ex.add_argument("--run", metavar="FILE.json", required=True, help="a portopt search result")
    ex.add_argument("--z", type=_finite, metavar="M")
    ex.add_argument("--alpha", type=_finite, metavar="DEG")
    ex.add_argument(
        "--format",
        choices=("portopt", "slicer"),
        default="portopt",
        help="portopt.port/1 JSON (default) or 3D Slicer markups (.mrk.json: the port, the "
        "tumour and the RCM, the insertion line, the planned tip path; LPS mm)",
    )
    ex.add_argument("--out", metavar="PORT.json", required=True)

    rp = sub.add_parser(
        "report", help="write the case report of a search (one self-contained HTML page)"
    )
    rp.add_argument("--run", metavar="FILE.json", required=True, help="a portopt search result")
    rp.add_argument("--z", type=_finite, metavar="M", help="the port's z [m] (default: best)")
    rp.add_argument("--alpha", type=_finite, metavar="DEG", help="the port's alpha [deg]")
    rp.add_argument("--out", metavar="REPORT.html", required=True)

    _add_import(sub)

    tb = sub.add_parser("table", help="print the paper's Table I of a search (Markdown)")
    tb.add_argument("--run", metavar="FILE.json", required=True, help="a portopt search result")

    sv = sub.add_parser("serve", help="start the browser app")
    sv.add_argument(
        "--host",
        default="127.0.0.1",
        help="bind address (default 127.0.0.1: this machine only; the page has no login, so "
        "any other address prints a warning; see docs/deployment.md)",
    )
    sv.add_argument("--port", type=_port_number, default=8080)
    sv.add_argument("--scene", metavar="FILE")
    sv.add_argument("--workers", type=_positive_int, metavar="N")
    sv.add_argument(
        "--store",
        metavar="FILE.db",
        help="SQLite result store (default: $PORTOPT_STORE, else runs.db in the user's data "
        "directory)",
    )
    return p


def _add_import(sub: Any) -> None:
    """``portopt import segmentation PATH --out DIR ...`` (docs/imaging.md)."""
    im = sub.add_parser("import", help="import a case from hospital data (docs/imaging.md)")
    kinds = im.add_subparsers(dest="import_kind", required=True, parser_class=_Parser)
    seg = kinds.add_parser(
        "segmentation",
        help="a TotalSegmentator folder, a multi-label NIfTI, a 3D Slicer .seg.nrrd or a "
        "folder of Slicer models -> DIR/scene.json (portopt.scene/2) and its meshes",
    )
    seg.add_argument("path", metavar="PATH", help="the segmentation (file or folder)")
    seg.add_argument("--out", metavar="DIR", required=True, help="new (or empty) case folder")
    seg.add_argument(
        "--organs",
        metavar="A,B,...",
        help="structures to avoid (default: a renal approach's, see docs/imaging.md)",
    )
    seg.add_argument("--tumor", metavar="LABEL", help="the structure that is the tumour")
    seg.add_argument(
        "--tumor-center",
        type=_finite,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="tumour centre, RAS mm",
    )
    seg.add_argument("--tumor-radius", type=_finite, metavar="R", help="contour radius, mm")
    seg.add_argument(
        "--tumor-normal",
        type=_finite,
        nargs=3,
        metavar=("NX", "NY", "NZ"),
        help="cutting plane normal, RAS",
    )
    seg.add_argument(
        "--tumor-margin",
        type=_finite,
        metavar="MM",
        default=5.0,
        help="resection margin round a --tumor structure, mm (default 5)",
    )
    seg.add_argument(
        "--to-base",
        metavar="FILE.json",
        help='{"to_base": 4x4}: RAS metres -> '
        "robot base (default: supine on the table as in the default case)",
    )
    seg.add_argument(
        "--label-table",
        metavar="FILE.json",
        help='{"1": "kidney_left", ...} '
        "for a multi-label NIfTI (default: TotalSegmentator's 'total' classes)",
    )
    seg.add_argument(
        "--mesh-space",
        metavar="RAS|LPS",
        help="coordinate system of model files without a SPACE= tag (default LPS, as 3D Slicer)",
    )
    seg.add_argument(
        "--ct",
        metavar="CT.nii.gz",
        help="the CT (HU) the segmentation was made from: the skin is its body when there "
        "is no body mask, and the table top is the skin's back (docs/imaging.md)",
    )


# ------------------------------------------------------------------ helpers
def _scene(path: str | None):
    from .case.io import default_scene, load_scene

    scene = default_scene() if path is None else load_scene(path)
    for line in scene.warnings():  # meshes repaired while reading: said once, not hidden
        print(f"warning: {line}", file=sys.stderr)
    return scene


def _check_out(path: str, flag: str = "--out") -> Path:
    """Fail before any work if the output cannot be written."""
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise InputError(f"{flag}: {path} is a directory, expected a file name")
    if not parent.is_dir():
        raise InputError(f"{flag}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InputError(f"{flag}: directory {parent} is not writable")
    return out


def _write_json(out: Path, doc: Any) -> None:
    """Write atomically (temp file + fsync + rename) so a crash never leaves half a file.

    If ``out`` cannot be written after the work is done (disk full, directory removed
    meanwhile), the result goes to the system's temp directory instead and the error
    line says where: a finished search is never lost. ``out`` keeps its old content.
    """
    from .files import safe_filename, write_json_atomic

    try:
        write_json_atomic(out, doc)
        return
    except OSError as err:
        reason = err.strerror or str(err)
    rescue = Path(tempfile.gettempdir()) / safe_filename(f"portopt-{os.getpid()}-{out.name}")
    try:
        write_json_atomic(rescue, doc)
    except OSError:
        raise InputError(f"--out: cannot write {out}: {reason}") from None
    raise InputError(f"--out: cannot write {out}: {reason}; the result was saved to {rescue}")


def _read_json(path: str, flag: str) -> Any:
    from .case.scene import json_error_text

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{flag}: file not found: {path}")
    try:
        return json.loads(p.read_bytes().decode("utf-8"))
    except json.JSONDecodeError as err:
        raise InputError(
            f"{flag}: {path} is not valid JSON: line {err.lineno} column {err.colno}: "
            f"{json_error_text(err.msg)}"
        ) from None
    except UnicodeDecodeError as err:
        raise InputError(
            f"{flag}: {path} is not valid JSON: not UTF-8 text ({err.reason})"
        ) from None
    except RecursionError:
        raise InputError(f"{flag}: {path} is nested too deeply to be a portopt document") from None
    except ValueError as err:  # e.g. an integer of more than 4300 digits
        raise InputError(f"{flag}: {path} is not valid JSON: {err}") from None
    except OSError as err:
        raise InputError(f"{flag}: cannot read {path}: {err.strerror or err}") from None


def _region_overrides(args: argparse.Namespace) -> dict[str, float | None]:
    from .case.scene import check_alpha_deg

    for flag, value in (("--alpha-min", args.alpha_min), ("--alpha-max", args.alpha_max)):
        if value is not None:
            check_alpha_deg(value, flag)
    return {
        "z_min_m": args.z_min,
        "z_max_m": args.z_max,
        "z_step_m": args.z_step,
        "alpha_min_deg": args.alpha_min,
        "alpha_max_deg": args.alpha_max,
        "alpha_step_deg": args.alpha_step,
    }


def _flagged(err: SceneError) -> SceneError:
    msg = str(err)
    for field, flag in FLAG_OF_FIELD.items():
        if msg.startswith(f"{field}: "):  # the field named once: "--base-dx (robot…): …"
            return SceneError(f"{flag} ({field}): {msg.removeprefix(f'{field}: ')}")
        if field in msg or field.removeprefix("region.") in msg:
            return SceneError(f"{flag} ({field}): {msg}" if field in msg else f"{flag}: {msg}")
    return err


# ----------------------------------------------------------------- commands
def cmd_scene(args: argparse.Namespace) -> int:
    if args.example is not None:
        return _write_example(args.example, args.out)
    # Through _scene: a mesh repaired while reading says so (one warning: line) here too.
    scene = _scene(None if args.default else args.check)
    doc = scene.to_dict()
    if args.out:
        _write_json(_check_out(args.out), doc)
    elif args.check:
        print(
            f"ok: {args.check} is a valid {doc['schema']} scene "
            f"({scene.region.size} ports, hash {scene.hash()})"
        )
    else:
        print(json.dumps(doc, indent=1))
    return 0


#: ``--avoidance``'s help (search and simulate).
AVOIDANCE_HELP = (
    "steer the whole arm clear of the table and the body: a velocity damper per arm "
    "capsule nearer than safety.influence_m, in every HQP level (docs/method.md)"
)

#: The shipped example cases (``portopt scene --example NAME``): each is a scene file or a
#: folder under portopt_core.assets' scenes/, written out as DIR/scene.json (+ meshes).
EXAMPLES: dict[str, tuple[str, ...]] = {
    "default": ("scenes", "default.json"),
    "mesh-phantom": ("scenes", "mesh-phantom"),
}


def _example_files(name: str) -> dict[str, bytes]:
    """The files of the example ``name``: file name in DIR → its bytes, as shipped."""
    from .assets import path

    if name not in EXAMPLES:
        raise InputError(f"--example: no example {name!r} (examples: {', '.join(EXAMPLES)})")
    src = path(*EXAMPLES[name])
    if src.is_file():
        return {"scene.json": src.read_bytes()}
    # every file of the folder: the scene and the meshes it names, relative to it
    return {f.name: f.read_bytes() for f in sorted(src.iterdir()) if f.is_file()}


def _write_example(name: str, out: str | None) -> int:
    """``portopt scene --example NAME --out DIR``: copy a shipped case into DIR.

    DIR is created. Files already there with the same bytes are left alone (running it
    twice is harmless); if any file of the case exists with other content nothing is
    written and the error names it: an edited case is never overwritten.
    """
    from .files import atomic_open

    files = _example_files(name)
    if out is None:
        raise InputError(
            f"--example {name} needs --out DIR (the case is a folder: scene.json"
            + (" and its mesh files)" if len(files) > 1 else ")")
        )
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--out: {out} is a file, expected a folder for the example's files")
    clash = [f for f in files if (folder / f).exists() and (folder / f).read_bytes() != files[f]]
    if clash:
        more = f" and {len(clash) - 1} more of the example's files" if len(clash) > 1 else ""
        raise InputError(
            f"--out: {folder / clash[0]} already exists with other content{more}; nothing "
            "was written (remove it or choose another --out folder)"
        )
    new = [f for f in files if not (folder / f).exists()]
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for f in new:
            # bytes as shipped (binary: no newline translation), each file atomically
            with atomic_open(folder / f, "wb", None) as stream:
                stream.write(files[f])
    except OSError as err:
        raise InputError(f"--out: cannot write to {out}: {err.strerror or err}") from None
    meshes = f" and {len(files) - 1} mesh files" if len(files) > 1 else ""
    if new:
        print(f"wrote {folder / 'scene.json'}{meshes} (example {name!r})")
    else:
        print(f"{folder} already holds the example {name!r} (scene.json{meshes}); unchanged")
    return 0


def cmd_search(args: argparse.Namespace) -> int:
    # First, before the slow imports: a signal during them would otherwise kill the
    # command without a word, or be lost (a KeyboardInterrupt raised while the app's
    # libraries import is swallowed: seen with the app's server module). Until the search
    # starts nothing runs: a signal then ends the command at once.
    before = leave_now(130, 2, "error: interrupted ({signal}) before the search started\n")
    with StopRequest(on_first=_search_interrupted, on_again=_abort, before_start=before) as stop:
        return _search(args, stop)


def _search_interrupted(signum: int) -> None:
    sys.stderr.write(
        f"\ninterrupted ({signal_name(signum)}): stopping the workers, then writing what "
        "is done (Ctrl-C again to abort)\n"
    )


def _abort(signum: int) -> None:  # noqa: ARG001
    raise KeyboardInterrupt


def _search(args: argparse.Namespace, stop: StopRequest) -> int:
    """``portopt search``: SIGINT, SIGTERM and SIGHUP stop it the same way (what finished
    is written, exit 130); a second one aborts (nothing written, exit 130)."""
    from .search import run_search
    from .sim.simulate import ControllerConfig

    out = _check_out(args.out)
    if args.store:
        _check_out(args.store, "--store")
        _check_store(args.store)
    if args.dask:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise InputError(
                "--dask: the 'distributed' package is not installed "
                "(pip install 'portopt[dask]'); run without --dask for local workers"
            ) from None
    scene = _scene(args.scene)
    try:
        scene = scene.with_region(**_region_overrides(args))
        scene = scene.with_base_grid(
            dx_m=args.base_dx, dy_m=args.base_dy, dyaw_deg=args.base_dyaw
        )
    except SceneError as err:
        raise _flagged(err) from None

    if args.quiet and not args.dask:
        from .sim.controller_cache import COMPILING_LONG, controller_compiled

        if controller_compiled() is False:  # the bar says it with the time; quiet: once
            sys.stderr.write(f"{COMPILING_LONG}\n")
    stop.started()  # from here a signal stops the search cleanly (what finished is kept)
    try:
        res = run_search(
            scene,
            resilience=not args.no_resilience,
            exhaustive=args.exhaustive,
            refine=args.refine,
            config=ControllerConfig(avoidance=True) if args.avoidance else None,
            workers=args.workers,
            store_path=args.store,
            should_stop=stop.event.is_set,
            dask_address=args.dask,
            progress=not args.quiet,
        )
    except OSError as err:  # e.g. the dask scheduler cannot be reached
        raise InputError(f"--dask {args.dask}: {err}") from None
    _write_json(out, res.to_dict())
    st = res.stats
    best, plain = res.best, res.best_plain
    pairs = f" (port, base) pairs over {st['bases']} robot bases" if "bases" in st else " ports"
    sys.stderr.write(
        f"{st['grid_ports']}{pairs} ({st['feasible_ports']} feasible), {st['simulations']} "
        f"simulations, {st['reused']} reused, {st['skipped']} skipped (not needed), "
        + (f"{st['proved']} proven out of reach, " if st.get("proved") else "")
        + f"{st['wall_s']:.1f} s on {st['workers']} workers\n"
    )
    lost = {k: int(st.get(k) or 0) for k in ("faults", "timeouts", "worker_deaths")}
    if lost["faults"]:
        # A simulation that raised is a fault, never a quiet "infeasible": say so.
        extra = ", ".join(
            f"{v} {k.replace('_', ' ')}" for k, v in lost.items() if v and k != "faults"
        )
        sys.stderr.write(
            f"{lost['faults']} port(s) could not be simulated (faults"
            + (f": {extra}" if extra else "")
            + "; their reasons say why, the cause is logged above)\n"
        )
    if best is not None:
        sys.stderr.write(f"best port: {_where(best)}{_at_base(best)}\n")
    if best is None and st.get("no_resilient_reason"):
        sys.stderr.write(f"{st['no_resilient_reason']}\n")
    if plain is not None and res.resilience:
        sys.stderr.write(
            f"best plain (not resilient): {_where(plain)}{_at_base(plain)}\n"
        )
    if args.refine:
        r = res.extra.get("best_refined")
        sys.stderr.write(
            "refined (1 cm / 1 deg): no port with a full F* to refine round\n"
            if r is None
            else f"best refined: {_where(r)} ({st['refine_simulations']} more simulations)\n"
        )
    sys.stderr.write(f"wrote {out}\n")
    return 130 if res.cancelled else 0


def _where(port: dict[str, Any]) -> str:
    """A port in the units of the flags that take it: "z = 0.1 m, alpha = 100 deg
    (--z 0.1 --alpha 100)", so that it can be pasted into export and report."""
    z, a = float(port["z_m"]), float(port["alpha_deg"])
    return f"z = {z:g} m, alpha = {a:g} deg (--z {z:g} --alpha {a:g})"


def _at_base(port: dict[str, Any]) -> str:
    """", from the base at dx +10.0 cm, dy 0.0 cm, yaw +15 deg" for a pair; "" without."""
    b = port.get("base")
    if b is None:
        return ""
    o = b["offset"]
    return (
        f", from the base moved dx {o['dx_m'] * 100:+.1f} cm, dy {o['dy_m'] * 100:+.1f} cm, "
        f"yaw {o['dyaw_deg']:+g} deg"
    )


def cmd_simulate(args: argparse.Namespace) -> int:
    from .case.scene import check_alpha_deg
    from .outputs.export import trajectory_document
    from .sim.simulate import ControllerConfig, Simulator

    out = _check_out(args.out)
    check_alpha_deg(args.alpha, "--alpha")
    scene = _scene(args.scene)
    half = scene.torso.length_m / 2
    if abs(args.z) > half + 1e-12:
        raise InputError(f"--z must be within the torso's half length {half:g} m, got {args.z:g}")
    t0 = time.perf_counter()
    sim = Simulator(scene, ControllerConfig(avoidance=args.avoidance))
    run = sim.run(args.z, args.alpha, record=True)
    doc = trajectory_document(run, sim.robot.lower, sim.robot.upper)
    doc["wall_s"] = time.perf_counter() - t0
    _write_json(out, doc)
    status = "feasible" if run.feasible else f"infeasible: {run.reason}"
    extra = ""
    if run.metrics is not None:
        extra = (
            f", RCM max {run.rcm_max_m * 1e3:.2f} mm, tip max "
            f"{run.tip_max_m * 1e3:.2f} mm, F = {run.metrics.F:.4g}"
        )
    sys.stderr.write(
        f"z = {args.z:g} m, alpha = {args.alpha:g} deg: {status}{extra} "
        f"({doc['wall_s']:.2f} s); wrote {out}\n"
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .case.scene import check_alpha_deg, scene_from_dict
    from .outputs.export import find_port, port_document, search_summary

    out = _check_out(args.out)
    if args.alpha is not None:
        check_alpha_deg(args.alpha, "--alpha")
    doc = _read_json(args.run, "--run")
    if not isinstance(doc, dict) or doc.get("schema") != "portopt.search/1":
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise InputError(f"--run: expected a 'portopt.search/1' document, got schema {got!r}")
    try:
        scene = scene_from_dict(doc["scene"])
    except KeyError:
        raise InputError("--run: the search document has no 'scene'") from None
    try:
        port, is_best = find_port(doc, args.z, args.alpha)
        if args.format == "slicer":
            from .outputs.slicer import slicer_markups

            port_doc = slicer_markups(port, scene, is_best)
        else:
            port_doc = port_document(port, scene, is_best, search=search_summary(doc, scene))
    except (KeyError, TypeError, AttributeError) as err:
        raise InputError(
            f"--run: malformed search document ({type(err).__name__}: {err})"
        ) from None
    _write_json(out, port_doc)
    sys.stderr.write(f"wrote {out}\n")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """``portopt report``: the case report of a search's port (its best by default)."""
    from .case.scene import check_alpha_deg, scene_from_dict
    from .files import write_text_atomic
    from .outputs.case_report import check_search_document, render_report

    out = _check_out(args.out)
    if (args.z is None) != (args.alpha is None):
        raise InputError("--z and --alpha must be given together")
    if args.alpha is not None:
        check_alpha_deg(args.alpha, "--alpha")
    doc = check_search_document(_read_json(args.run, "--run"), "--run")
    try:
        scene = scene_from_dict(doc["scene"])
    except SceneError as err:
        raise InputError(f"--run: the search's scene is not valid: {err}") from None
    port = None if args.z is None else (args.z, args.alpha)
    t0 = time.perf_counter()
    try:
        text = render_report(doc, scene, port=port)
    except (KeyError, TypeError, AttributeError) as err:
        raise InputError(
            f"--run: malformed search document ({type(err).__name__}: {err})"
        ) from None
    try:
        write_text_atomic(out, text)
    except OSError as err:
        raise InputError(f"--out: cannot write {out}: {err.strerror or err}") from None
    sys.stderr.write(
        f"wrote {out} ({len(text.encode('utf-8')) / 1e6:.1f} MB, "
        f"{time.perf_counter() - t0:.1f} s)\n"
    )
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """``portopt import segmentation``: the work is portopt_core.imaging's."""
    from .imaging import ImportOptions, check_dependencies, import_segmentation
    from .imaging.labels import read_label_table
    from .imaging.models import check_mesh_space
    from .imaging.registration import read_to_base

    check_dependencies()
    options = ImportOptions(
        organs=None if args.organs is None else args.organs.split(","),
        tumor_label=args.tumor,
        tumor_center_ras_mm=args.tumor_center,
        tumor_radius_mm=args.tumor_radius,
        tumor_normal_ras=args.tumor_normal,
        tumor_margin_m=args.tumor_margin / 1000.0,
        to_base=None if args.to_base is None else read_to_base(Path(args.to_base)),
        to_base_file=args.to_base,
        label_table=None if args.label_table is None else read_label_table(Path(args.label_table)),
        mesh_space=check_mesh_space(args.mesh_space),
        ct=None if args.ct is None else Path(args.ct),
    )
    res = import_segmentation(Path(args.path), Path(args.out), options)
    for line in res.warnings:
        print(f"warning: {line}", file=sys.stderr)
    for s in res.structures:
        print(f"{s.role} {s.name}: {s.faces} faces ({s.faces_before} before decimation)")
    host = f", host organ {res.tumor_host}" if res.tumor_host else ""
    print(f"wrote {res.scene_path} ({res.kind}{host}; {res.wall_s:.1f} s)")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from .outputs.table import table_one_markdown

    doc = _read_json(args.run, "--run")
    if not isinstance(doc, dict) or doc.get("schema") != "portopt.search/1":
        raise InputError("--run: expected a 'portopt.search/1' document")
    print(table_one_markdown(doc))
    return 0


def _check_store(path: str | None) -> Path:
    """Fail before any work if ``--store`` is not a usable portopt store (None: the
    default store, whose directory is created)."""
    from .search.store import ResultStore, StoreError, default_store_path

    p = Path(path) if path is not None else default_store_path()
    if path is None:
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(f"--store: cannot create {p.parent}: {err.strerror}") from None
    else:
        _check_out(path, "--store")
    try:
        ResultStore(p).close()
    except StoreError as err:
        raise InputError(f"--store: {err}") from None
    return p


#: The entry-point group through which the browser app registers its ``serve`` (the
#: engine never imports the app: pyproject.toml's ``[project.entry-points."portopt.app"]``).
APP_ENTRY_GROUP = "portopt.app"


def _app_entry() -> Callable[..., object]:
    """The app's ``serve`` function, found through its registered entry point."""
    from importlib.metadata import entry_points

    found = entry_points(group=APP_ENTRY_GROUP, name="serve")
    if not found:
        raise InputError(
            "portopt serve needs the browser app (portopt_app), which is not installed: "
            "pip install -e . from the repository"
        )
    return next(iter(found)).load()


def cmd_serve(args: argparse.Namespace) -> int:
    """``portopt serve``: SIGINT, SIGTERM and SIGHUP, at any moment, stop it cleanly
    (exit 0); a second one while stopping exits at once (128 + its number)."""
    # Before importing the app (seconds): see cmd_search.
    before = leave_now(0, 1, "portopt app: stopped before it started ({signal})\n")
    with StopRequest(on_again=exit_now, before_start=before) as stop:
        serve = _app_entry()
        scene = _scene(args.scene)
        store = _check_store(args.store)
        stop.started()  # from here serve() builds the app: a signal stops it cleanly
        serve(
            scene,
            host=args.host,
            port=args.port,
            workers=args.workers,
            store_path=store,
            block=True,
            stop=stop,
        )
    return 0


COMMANDS = {
    "scene": cmd_scene,
    "search": cmd_search,
    "simulate": cmd_simulate,
    "export": cmd_export,
    "import": cmd_import,
    "table": cmd_table,
    "report": cmd_report,
    "serve": cmd_serve,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except PortOptError as err:
        sys.stderr.write(f"error: {_one_line(str(err))}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        return 130
    except Exception as err:  # an internal failure: say so, keep it short, exit 1
        sys.stderr.write(
            f"internal error: {type(err).__name__}: {err}\n"
            "(please report it; set PORTOPT_DEBUG=1 for the traceback)\n"
        )
        if os.environ.get("PORTOPT_DEBUG"):
            raise
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
