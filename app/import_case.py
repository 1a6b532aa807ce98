"""A segmentation uploaded in the page, imported into a case from the app.

Takes a ``.seg.nrrd``, a multi-label NIfTI (with an optional label-table JSON sent first),
or a ``.zip`` without ``scene.json`` holding a TotalSegmentator folder, Slicer models or one
such file. :mod:`app.upload` stages it (same checks as a case) as an :class:`ImportJob`;
:class:`CaseImporter` runs :func:`run_import` in the helper process (never a server thread);
:meth:`app.upload.CaseUploads.finish_import` moves and reads the case, then it is loaded. A
refusal is the importer's one-line ``error:`` text (staged paths replaced by the upload's
name), nothing loaded. The importer's defaults, the tumour the one structure
:data:`TUMOR_NAME` matches. The flow in full: docs/method.md, ``app/import_case.py``.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from portopt_core.errors import InputError, PortOptError

__all__ = [
    "KIND_WORDS",
    "TUMOR_NAME",
    "CaseImporter",
    "ImportJob",
    "find_tumor",
    "import_report",
    "run_import",
    "structure_names",
]

#: A structure whose canonical name holds one of these words is the tumour.
TUMOR_NAME = re.compile(
    r"(^|_)(tumou?rs?|lesions?|mass|masses|neoplasms?|carcinomas?|cancer|rcc)(_|$)"
)
#: The importer's input kinds in a surgeon's words.
KIND_WORDS = {
    "totalsegmentator-folder": "a TotalSegmentator output folder",
    "multilabel-nifti": "a multi-label NIfTI",
    "slicer-seg-nrrd": "a 3D Slicer segmentation",
    "model-folder": "a folder of 3D Slicer models",
}
_MISSING_DEFAULT = re.compile(r"^default organ '([^']+)' (does not exist|is empty) in ")


@dataclass(frozen=True)
class ImportJob:
    """A segmentation staged for import.

    Attributes:
        source: the staged file or folder the importer reads; work: the job's private pending
            folder (holds ``source``; the case is written to ``work/out``), removed at the end.
        upload: the uploaded file's name (how the page names the import).
        label_table: label value → name for a multi-label NIfTI (None: TotalSegmentator's);
            table_source: its upload name ("" without one).
        inside: the zip's extraction folder (files named ``upload.zip: <path in it>``);
            None: a file uploaded alone.
        tumor_center_ras_mm, tumor_radius_mm: the tumour placed in the page (RAS mm, as the
            CLI's ``--tumor-center``/``--tumor-radius``); None: the structure named as the tumour.
    """

    source: Path
    work: Path
    upload: str
    label_table: dict[int, str] | None = None
    table_source: str = ""
    inside: Path | None = None
    tumor_center_ras_mm: tuple[float, float, float] | None = None
    tumor_radius_mm: float | None = None
    #: The CLI's --to-base (a JSON {"to_base": 4×4} uploaded with it) and --ct (a CT
    #: NIfTI named ``ct.nii.gz``, or ``*_ct.nii.gz``, in the zip or uploaded before it).
    to_base: tuple[tuple[float, ...], ...] | None = None
    to_base_source: str = ""
    ct: Path | None = None
    ct_source: str = ""

    @property
    def out_dir(self) -> Path:
        """Where the importer writes the case (inside :attr:`work`)."""
        return self.work / "out"

    @property
    def preview_dir(self) -> Path:
        """Where a segmentation with no tumour is imported for the tumour step (a
        provisional tumour; never loaded as a case)."""
        return self.work / "preview"


# ------------------------------------------------------------------ the helper's side
def structure_names(path: Path, kind: str, label_table: dict[int, str] | None) -> list[str]:
    """The canonical names of the structures an input holds (what ``--tumor`` may name),
    read cheaply: file names, a ``.seg.nrrd``'s header, a multi-label NIfTI's table.

    A NIfTI file's header is read first (:func:`~portopt_core.imaging.volumes.
    read_nifti_header`, no voxels): a file that is not a readable NIfTI is refused in the
    importer's own words, as the command line refuses it, before any name is listed (a
    PNG renamed ``.nii.gz`` is not taken for a file of TotalSegmentator's 117 classes)."""
    from portopt_core.imaging import labels as lb
    from portopt_core.imaging.models import MODEL_SUFFIXES
    from portopt_core.imaging.volumes import (
        is_nifti,
        nifti_stem,
        read_nifti_header,
        read_seg_nrrd,
    )

    if kind == "totalsegmentator-folder":
        files = sorted(p for p in path.iterdir() if is_nifti(p))
        for p in files:
            read_nifti_header(p)
        return sorted({lb.canonical(nifti_stem(p)) for p in files})
    if kind == "model-folder":
        return sorted(
            {
                lb.canonical(p.name[: -len(p.suffix)])
                for p in path.iterdir()
                if p.is_file() and p.suffix.lower() in MODEL_SUFFIXES
            }
        )
    if kind == "multilabel-nifti":
        read_nifti_header(path)
        return sorted({lb.canonical(n) for n in (label_table or lb.TOTAL_CLASSES).values()})
    try:
        import slicerio

        seg = slicerio.read_segmentation(str(path), skip_voxels=True)
        return sorted({lb.canonical(s.get("name", "")) for s in seg["segments"]} - {""})
    except Exception:  # noqa: BLE001 - the importer's reader says what is wrong
        masks, _grid, _notes = read_seg_nrrd(path)
        return sorted(masks)


def find_tumor(names: list[str], where: str, kind: str) -> str:
    """The one structure of ``names`` that is the tumour (:data:`TUMOR_NAME`), else an
    InputError that says how to give one."""
    found = [n for n in names if TUMOR_NAME.search(n)]
    if len(found) == 1:
        return found[0]
    shown = ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else "")
    if found:
        raise InputError(
            f"{where} holds {len(found)} structures named as a tumour ({', '.join(found)}): "
            "keep one, the tumour to resect, or import from the command line with --tumor LABEL"
        )
    hint = (
        " (TotalSegmentator's classes have no tumour: upload a label-table JSON with the "
        "NIfTI that names the tumour's label)"
        if kind == "multilabel-nifti"
        else ""
    )
    raise InputError(
        f"{where} has no tumour structure (it has: {shown}){hint}: name the tumour's segment "
        "'tumor' (or tumour, lesion, mass), or import from the command line with --tumor "
        "LABEL or --tumor-center X Y Z --tumor-radius R"
    )


def _said(text: str, job: ImportJob) -> str:
    """``text`` with the staged paths replaced by the uploaded file's name: a staged file
    is the upload itself; a file inside a zip is ``upload.zip: its/path``."""
    if job.ct is not None:
        text = text.replace(str(job.ct), job.ct_source or job.ct.name)
    if job.inside is None:  # a file uploaded alone: its staged copy is the upload
        text = text.replace(str(job.source), job.upload)
    else:
        text = text.replace(str(job.inside) + "/", f"{job.upload}: ")
    for p in (job.source, job.inside, job.work):
        if p is not None:
            text = text.replace(str(p), job.upload)
    return text


def run_import(job: ImportJob) -> dict[str, Any]:
    """Import ``job`` into ``job.out_dir`` (runs in the helper process).

    Returns ``{"error": one line}`` for bad input (the importer's own text), else what
    was imported: ``kind``, ``tumor`` (the structure used), ``tumor_host``,
    ``structures`` (name, role, faces, faces_before), ``warnings`` and ``wall_s`` [s].
    """
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from portopt_core.imaging import ImportOptions, check_dependencies, import_segmentation
    from portopt_core.imaging.importer import input_kind

    try:
        check_dependencies()
        kind = input_kind(job.source)
        names = structure_names(job.source, kind, job.label_table)
        name = f"import of {job.upload}"
        if job.tumor_center_ras_mm is not None:
            # Placed in the page: the command line's --tumor-center/--tumor-radius.
            tumor = None
            options = ImportOptions(
                tumor_center_ras_mm=tuple(job.tumor_center_ras_mm),
                tumor_radius_mm=job.tumor_radius_mm,
                label_table=job.label_table,
                name=name,
                **_extra_options(job),
            )
        else:
            try:
                tumor = find_tumor(names, job.upload, kind)
            except InputError:
                if any(TUMOR_NAME.search(n) for n in names):
                    raise  # several tumours: the surgeon keeps one
                return _preview(job, kind, names)
            options = ImportOptions(
                tumor_label=tumor, label_table=job.label_table, name=name, **_extra_options(job)
            )
        res = import_segmentation(job.source, job.out_dir, options)
    except PortOptError as err:
        return {"error": _said(str(err), job)}
    return {
        "kind": res.kind,
        "tumor": tumor,
        "tumor_center_ras_mm": (
            None if job.tumor_center_ras_mm is None else list(job.tumor_center_ras_mm)
        ),
        "tumor_radius_mm": job.tumor_radius_mm,
        "to_base_source": job.to_base_source if job.to_base is not None else "",
        "ct_source": job.ct_source if job.ct is not None else "",
        "tumor_host": res.tumor_host,
        "structures": [
            {"name": s.name, "role": s.role, "faces": s.faces, "faces_before": s.faces_before}
            for s in res.structures
        ],
        "warnings": [_said(w, job) for w in res.warnings],
        "wall_s": float(res.wall_s),
    }


def _extra_options(job: ImportJob) -> dict[str, Any]:
    """The CLI's --to-base and --ct of a staged import, as ImportOptions' keywords."""
    out: dict[str, Any] = {}
    if job.to_base is not None:
        out["to_base"] = np.asarray(job.to_base, dtype=float)
        out["to_base_file"] = job.to_base_source
    if job.ct is not None:
        out["ct"] = job.ct
    return out


#: Where the preview's provisional tumour goes: the first of these present (else the
#: first organ the import keeps). It only makes the preview a valid scene; the surgeon
#: places the real one.
_PREVIEW_ORGANS = ("kidney_right", "kidney_left", "liver", "spleen", "pancreas")


def _provisional_centre(job: ImportJob, kind: str, names: list[str]) -> np.ndarray:
    """RAS [mm]: the centroid of an organ of the input (see _PREVIEW_ORGANS)."""
    from portopt_core.imaging import labels as lb
    from portopt_core.imaging.models import read_model
    from portopt_core.imaging.volumes import (
        is_nifti,
        masks_from_labels,
        nifti_stem,
        read_label_nifti,
        read_mask_nifti,
        read_seg_nrrd,
    )

    pool = [n for n in (*_PREVIEW_ORGANS, *lb.DEFAULT_ORGANS) if n in names]
    pool += [n for n in names if n not in pool and n not in lb.BODY_NAMES]
    if not pool:
        raise InputError(f"{job.upload} holds no organ to place a tumour on")
    want = pool[0]
    if kind == "totalsegmentator-folder":
        files = {lb.canonical(nifti_stem(p)): p for p in job.source.iterdir() if is_nifti(p)}
        for n in pool:
            try:
                mask, _ = read_mask_nifti(files[n], n)
            except (KeyError, InputError):  # TotalSegmentator writes empty masks too
                continue
            return mask.centroid_ras_mm()
    if kind == "model-folder":
        for p in sorted(job.source.iterdir()):
            if lb.canonical(p.stem.split(".")[0]) == want:
                surface, _ = read_model(p, None)
                return surface.centroid_m() * 1000.0
    if kind == "multilabel-nifti":
        labels, grid, _ = read_label_nifti(job.source)
        masks, _ = masks_from_labels(labels, grid, job.label_table or lb.TOTAL_CLASSES, "")
    else:
        masks, _grid, _ = read_seg_nrrd(job.source)
    for n in pool:
        if n in masks:
            return masks[n].centroid_ras_mm()
    raise InputError(f"{job.upload} holds no organ to place a tumour on")


def _preview(job: ImportJob, kind: str, names: list[str]) -> dict[str, Any]:
    """A segmentation with no tumour: imported into :attr:`ImportJob.preview_dir` with a
    provisional 10 mm tumour (only so that it is a valid scene), for the tumour step to
    draw its organs; the real import runs once the tumour is placed."""
    from portopt_core.imaging import ImportOptions, import_segmentation

    centre = _provisional_centre(job, kind, names)
    options = ImportOptions(
        tumor_center_ras_mm=tuple(float(v) for v in centre), tumor_radius_mm=10.0,
        label_table=job.label_table, name=f"import of {job.upload}", **_extra_options(job),
    )  # fmt: skip
    res = import_segmentation(job.source, job.preview_dir, options)
    return {
        "needs_tumor": True,
        "kind": res.kind,
        "preview": str(res.scene_path),
        "warnings": [_said(w, job) for w in res.warnings if "tumour" not in w],
        "wall_s": float(res.wall_s),
    }


# -------------------------------------------------------------------- the page's side
def _pretty(name: str) -> str:
    from .messages import pretty_name

    return pretty_name(name)


def import_report(report: dict[str, Any], upload: str, ports: int, total_s: float) -> list[str]:
    """What was imported, in a surgeon's words: one line each (plain text).

    ``ports``: the imported region's candidate ports; ``total_s``: the import's time in
    the app [s] (upload received → case loaded).
    """
    kind = KIND_WORDS.get(report.get("kind", ""), "a segmentation")
    lines = [f"Imported {upload} ({kind}) in {total_s:.1f} s."]
    organs = []
    for s in report.get("structures", []):
        faces = f"{s['faces']:,} triangles"
        if s["faces_before"] > s["faces"]:
            faces += f", simplified from {s['faces_before']:,}"
        if s["role"] == "skin":
            lines.append(f"Skin: {faces}.")
        else:
            organs.append(f"{_pretty(s['name'])} ({faces})")
    lines.append(f"Organs to avoid ({len(organs)}): {', '.join(organs)}.")
    host = report.get("tumor_host")
    placed = report.get("tumor_center_ras_mm")
    what = (
        f"placed in the page at R {placed[0]:.1f}, A {placed[1]:.1f}, S {placed[2]:.1f} mm "
        f"(RAS), radius {float(report.get('tumor_radius_mm') or 0):g} mm"
        if placed is not None
        else f"the structure '{report.get('tumor')}'"
    )
    lines.append(
        f"Tumour: {what}"
        + (f", on the {_pretty(host)}." if host else ", on no organ (none within 3 cm).")
    )
    placed = (
        f"Patient placed by the registration {report['to_base_source']}"
        if report.get("to_base_source")
        else "Patient placed supine on the table as in the default case (no registration given)"
    )
    lines.append(f"{placed}; ports: the paper's region, {ports} candidates over the right flank.")
    if report.get("ct_source"):
        lines.append(f"Skin and table from the CT {report['ct_source']}.")
    missing, other = [], []
    for w in report.get("warnings", []):
        m = _MISSING_DEFAULT.match(w)
        if m:
            missing.append(_pretty(m.group(1)))
        elif not w.startswith("no organ surface within 3 cm"):  # said with the tumour
            other.append(w)
    if missing:
        lines.append(
            f"Not in the segmentation, so not avoided: {', '.join(missing)} (of the default "
            "list of organs near a renal approach)."
        )
    lines += [f"Check: {w}." if not w.endswith(".") else f"Check: {w}" for w in other]
    lines.append("Next: set the permitted region if needed, then Run search.")
    return lines


class CaseImporter:
    """Runs staged imports in ``executor`` (the app's helper process), one at a time.

    ``uploads`` (:class:`app.upload.CaseUploads`) finishes a job (the case's folder, its
    reading); ``done(outcome, lines, client)`` is called with the result (an
    :class:`app.upload.Outcome`: a scene, or an error) and the report's lines, from a
    short-lived thread (never the executor's own).
    """

    def __init__(
        self,
        executor: Executor,
        uploads: Any,
        done: Callable[[Any, list[str], Any], None],
    ) -> None:
        self.executor = executor
        self.uploads = uploads
        self.done = done
        self._lock = threading.Lock()
        self.running: ImportJob | None = None
        self.closed = False
        #: The last finished import: the report and its times [s] (tests, benchmarks).
        self.last: dict[str, Any] | None = None

    def start(self, job: ImportJob, client: Any = None) -> str:
        """Submit ``job``; returns "" or why it was not started (another import runs)."""
        import time

        with self._lock:
            if self.closed or self.running is not None:
                self.uploads.drop_job(job)
                busy = self.running.upload if self.running is not None else ""
                return (
                    f"an import of {busy} is running: upload this one when it is done"
                    if busy
                    else "the app is stopping"
                )
            self.running = job
        t0 = time.perf_counter()
        try:
            fut = self.executor.submit(run_import, job)
        except RuntimeError:  # the executor was shut down (the app is stopping)
            with self._lock:
                self.running = None
            self.uploads.drop_job(job)
            return "the app is stopping"
        fut.add_done_callback(lambda f: self._finished(f, job, client, t0))
        return ""

    def close(self) -> None:
        """No new import starts; a running one's result is dropped."""
        with self._lock:
            self.closed = True

    def _finished(self, fut: Future, job: ImportJob, client: Any, t0: float) -> None:
        threading.Thread(
            target=self._finish, args=(fut, job, client, t0), name="portopt-import", daemon=True
        ).start()

    def _finish(self, fut: Future, job: ImportJob, client: Any, t0: float) -> None:
        import time

        try:
            if fut.cancelled() or self.closed:
                self.uploads.drop_job(job)
                return
            try:
                report = fut.result()
            except Exception as err:  # noqa: BLE001 - the helper died: say it in the page
                report = {"error": f"the import failed in the helper process ({err})"}
            out = self.uploads.finish_import(job, report)
        except BaseException:
            self.uploads.drop_job(job)
            raise
        finally:
            with self._lock:
                if self.running is job:
                    self.running = None
        total = time.perf_counter() - t0
        lines: list[str] = []
        if out.scene is not None:
            lines = import_report(report, job.upload, out.scene.region.size, total)
        self.last = {"report": report, "total_s": total, "error": out.error}
        if not self.closed:
            self.done(out, lines, client)
