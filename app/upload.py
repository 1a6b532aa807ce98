"""A case uploaded in the page: a scene JSON with its mesh files, or one ``.zip`` of them.

The files go into a private case folder (``<store>-cases/``, 0700), then the command line's
reader (:func:`portopt_core.case.io.load_scene`) reads the scene; nothing loaded is touched
until it succeeds, and a refused upload leaves no folder. Several uploads (``scene.json``
and its meshes, a *pending* case until all have come) or one zip. Names must be relative
paths inside the case; sizes are the command line's limits counted on decompressed bytes,
plus :data:`MAX_UPLOAD_BYTES` and :data:`MAX_UPLOAD_FILES`; files are created ``O_EXCL |
O_NOFOLLOW``, 0600; a case's folder is named by its content's hash. Segmentations are
staged for :mod:`app.import_case` (:data:`MAX_VOLUME_BYTES`, :data:`MAX_SEGMENTATION_FILES`).
The rules in full: docs/method.md, ``app/upload.py``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
import re
import secrets
import shutil
import stat
import tempfile
import threading
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from portopt_core.case.io import load_scene, scene_from_json
from portopt_core.case.meshes import MAX_MESH_BYTES, MESH_SUFFIXES
from portopt_core.case.scene import Scene
from portopt_core.case.values import MAX_ORGANS_V2, MAX_SCENE_BYTES
from portopt_core.errors import InputError, SceneError

from .import_case import ImportJob

#: Files one case may hold: the scene JSON, a skin and up to 16 organ meshes.
MAX_UPLOAD_FILES = 1 + 1 + MAX_ORGANS_V2
#: Bytes one case may hold in all [B] (its files, decompressed), and a zip's own size.
MAX_UPLOAD_BYTES = 200 * 2**20
#: What a case upload may hold.
SCENE_SUFFIX = ".json"
ZIP_SUFFIX = ".zip"
#: A segmentation's volume files (a NIfTI mask or label map, a 3D Slicer .seg.nrrd).
VOLUME_SUFFIXES = (".nii.gz", ".nii", ".nrrd")
#: Bytes one volume file may hold [B] (as sent: a .nii.gz stays compressed); the
#: importer's own limits on the voxels (docs/imaging.md) apply after.
MAX_VOLUME_BYTES = 200 * 2**20
#: Files a segmentation zip may hold (TotalSegmentator's "total" task writes 117 masks,
#: its "body" task 2 more).
MAX_SEGMENTATION_FILES = 256
#: Entries a zip made on macOS or Windows carries that are not part of the case.
_JUNK = re.compile(r"(^|/)(__MACOSX/|\.DS_Store$|Thumbs\.db$|desktop\.ini$)", re.IGNORECASE)
#: Pending folders older than this [s] are left-overs of a stopped app: removed at start.
STALE_PENDING_S = 3600.0
_CHUNK = 1 << 20


def _mib(n: int) -> str:
    return f"{n / 2**20:.0f} MiB"


def _shown(name: str, limit: int = 80) -> str:
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(name))
    return text if len(text) <= limit else text[: limit - 1] + "…"


def is_volume(name: str) -> bool:
    """Whether ``name`` is a segmentation's volume file (:data:`VOLUME_SUFFIXES`)."""
    return str(name).lower().endswith(VOLUME_SUFFIXES)


def limit_for(name: str) -> int:
    """Largest size [B] of one file of a case: the command line's limit for its kind."""
    if is_volume(name):
        return MAX_VOLUME_BYTES
    suffix = PurePosixPath(name).suffix.lower()
    if suffix == SCENE_SUFFIX:
        return MAX_SCENE_BYTES
    if suffix in MESH_SUFFIXES:
        return MAX_MESH_BYTES
    if suffix == ZIP_SUFFIX:
        return MAX_UPLOAD_BYTES
    raise SceneError(
        f"{_shown(name)}: not a scene (.json), a mesh ({' '.join(MESH_SUFFIXES)}), a "
        "segmentation (.seg.nrrd .nii .nii.gz) or a .zip of them"
    )


def upload_refusal(name: str, size_bytes: int) -> str:
    """Why an upload announced as ``name`` of ``size_bytes`` [B] is refused before it is
    sent ("" to take it): a kind of file a case does not hold, or over its limit."""
    try:
        limit = limit_for(name)
    except SceneError as err:
        return f"{err}: refused."
    if size_bytes > limit:
        return (
            f"{_shown(name)} is {size_bytes / 2**20:.1f} MiB, more than the command line's "
            f"limit for a {PurePosixPath(name).suffix.lower()} file ({_mib(limit)}): refused "
            "before it was sent."
        )
    return ""


def relative_path(name: str, where: str) -> PurePosixPath:
    """``name`` as a relative path that stays inside its case folder, else SceneError.

    ``where`` names it in the message (``case.zip: entry``, ``organs[2].mesh``).
    """
    text = str(name)
    bad = ""
    if not text or text in (".", "./"):
        bad = "an empty path"
    elif any(not c.isprintable() for c in text):
        bad = "a control character"
    elif "\\" in text:
        bad = "a backslash (write paths with /)"
    elif text.startswith("/") or re.match(r"^[A-Za-z]:", text):
        bad = "an absolute path"
    else:
        parts = [p for p in text.split("/") if p not in ("", ".")]
        if ".." in parts:
            bad = "'..'"
        elif not parts:
            bad = "an empty path"
    if bad:
        raise SceneError(
            f"{where} {_shown(text)} is refused: it holds {bad}; a path in an uploaded case "
            "must stay inside it (relative, no absolute path or ..)"
        )
    return PurePosixPath(*[p for p in text.split("/") if p not in ("", ".")])


def scene_meshes(doc: Any) -> list[tuple[str, str]]:
    """(field, path) of every mesh file a scene document names (skin first)."""
    out: list[tuple[str, str]] = []
    if not isinstance(doc, dict):
        return out
    skin = doc.get("skin")
    if isinstance(skin, dict) and isinstance(skin.get("mesh"), str):
        out.append(("skin.mesh", skin["mesh"]))
    organs = doc.get("organs")
    if isinstance(organs, list):
        for i, o in enumerate(organs):
            if isinstance(o, dict) and isinstance(o.get("mesh"), str):
                out.append((f"organs[{i}].mesh", o["mesh"]))
    return out


def _private_dir(path: Path) -> Path:
    """``path`` as a folder of this user only (made 0700), refusing a symlink or a folder
    someone else owns (the store may live in a shared place)."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(path)
    except OSError as err:
        raise SceneError(f"cannot make the case folder {path}: {err.strerror or err}") from None
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise SceneError(f"the case folder {path} is not a plain folder (a link?): refused")
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise SceneError(f"the case folder {path} belongs to another user: refused")
    if st.st_mode & 0o077:
        os.chmod(path, 0o700)
    return path


def _write_new(path: Path, chunks, limit: int, where: str) -> int:
    """Write ``chunks`` (bytes) to a new file (exclusive, no link followed, 0600); at most
    ``limit`` bytes, else SceneError (the partial file removed). Returns the size [B]."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    size = 0
    try:
        with os.fdopen(fd, "wb") as fh:
            for chunk in chunks:
                size += len(chunk)
                if size > limit:
                    raise SceneError(
                        f"{where} is larger than {_mib(limit) if limit >= 2**20 else limit} "
                        f"{'' if limit >= 2**20 else 'bytes '}(the command line's limit)"
                    )
                fh.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return size


def content_hash(folder: Path) -> str:
    """sha256 over the folder's files (relative paths and contents), first 16 hex digits."""
    h = hashlib.sha256()
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(p.relative_to(folder).as_posix().encode() + b"\0")
        with open(p, "rb") as fh:
            for chunk in iter(functools.partial(fh.read, _CHUNK), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()[:16]


def unzip_case(data: bytes, name: str, folder: Path) -> None:
    """Extract a case zip into ``folder`` (empty), refusing anything unsafe (see the
    module's note). Raises SceneError with one line naming the zip and the entry."""
    where = _shown(name)
    if len(data) > MAX_UPLOAD_BYTES:
        raise SceneError(f"{where} is {_mib(len(data))}, more than {_mib(MAX_UPLOAD_BYTES)}")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError) as err:
        raise SceneError(f"{where} is not a zip file ({_shown(str(err), 120)})") from None
    entries = []
    for info in infos:
        if _JUNK.search(info.filename):
            continue
        rel = relative_path(info.filename, f"{where}: entry")
        if info.is_dir():
            continue
        mode = (info.external_attr >> 16) & 0o170000
        if mode == stat.S_IFLNK:
            raise SceneError(f"{where}: entry {_shown(info.filename)} is a symbolic link: refused")
        if mode not in (0, stat.S_IFREG):
            raise SceneError(f"{where}: entry {_shown(info.filename)} is not a plain file: refused")
        if info.flag_bits & 0x1:
            raise SceneError(f"{where}: entry {_shown(info.filename)} is encrypted: refused")
        limit = limit_for(rel.name)
        if rel.suffix.lower() == ZIP_SUFFIX:
            raise SceneError(f"{where}: entry {_shown(info.filename)} is a zip in the zip: refused")
        if info.file_size > limit:
            raise SceneError(
                f"{where}: entry {_shown(info.filename)} is {_mib(info.file_size)}, more than "
                f"the command line's limit ({_mib(limit)})"
            )
        entries.append((info, rel, limit))
    if not entries:
        raise SceneError(f"{where} holds no files")
    # A zip with a volume file, or without any JSON, is a segmentation (app.import_case).
    segmentation = any(is_volume(rel.name) for _i, rel, _l in entries) or not any(
        rel.suffix.lower() == SCENE_SUFFIX for _i, rel, _l in entries
    )
    if segmentation and len(entries) > MAX_SEGMENTATION_FILES:
        raise SceneError(
            f"{where} holds {len(entries)} files, more than a segmentation zip may "
            f"({MAX_SEGMENTATION_FILES})"
        )
    if not segmentation and len(entries) > MAX_UPLOAD_FILES:
        raise SceneError(
            f"{where} holds {len(entries)} files, more than a case has ({MAX_UPLOAD_FILES}: "
            "scene.json, a skin and up to 16 organ meshes)"
        )
    seen: set[str] = set()
    total = 0
    for info, rel, limit in entries:
        key = rel.as_posix().lower()  # case-insensitive file systems: no two names alike
        if key in seen:
            raise SceneError(f"{where}: entry {_shown(info.filename)} appears twice")
        seen.add(key)
        room = min(limit, MAX_UPLOAD_BYTES - total)
        try:
            with zf.open(info) as src:
                total += _write_new(
                    folder.joinpath(*rel.parts),
                    iter(functools.partial(src.read, _CHUNK), b""),
                    room,
                    f"{where}: entry {_shown(info.filename)}"
                    + ("" if room == limit else f" (the case passes {_mib(MAX_UPLOAD_BYTES)})"),
                )
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as err:
            raise SceneError(
                f"{where}: entry {_shown(info.filename)} cannot be read ({_shown(str(err), 120)})"
            ) from None
        except NotImplementedError as err:  # a compression method Python does not have
            raise SceneError(
                f"{where}: entry {_shown(info.filename)} uses an unsupported compression "
                f"({_shown(str(err), 80)})"
            ) from None


def find_scene_file(folder: Path, where: str) -> Path:
    """The one scene JSON of an extracted case (``scene.json`` if several), else SceneError."""
    found = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() == ".json")
    if not found:
        raise SceneError(f"{where} holds no scene file (scene.json)")
    if len(found) > 1:
        named = [p for p in found if p.name.lower() == "scene.json"]
        if len(named) != 1:
            listed = ", ".join(p.relative_to(folder).as_posix() for p in found[:4])
            raise SceneError(
                f"{where} holds {len(found)} JSON files ({listed}): name the scene scene.json "
                "or keep one"
            )
        return named[0]
    return found[0]


def segmentation_in(folder: Path, where: str) -> Path | None:
    """What to import from an extracted zip (a file or the folder of its masks or models),
    or None when the zip is a case (it has ``scene.json``, or no volume file but a JSON).
    SceneError when it holds a segmentation in a form the importer cannot take whole."""
    from portopt_core.imaging.models import MODEL_SUFFIXES

    files = sorted(p for p in folder.rglob("*") if p.is_file())
    if any(p.name.lower() == "scene.json" for p in files):
        return None
    vols = [p for p in files if is_volume(p.name)]
    models = [p for p in files if p.suffix.lower() in MODEL_SUFFIXES]
    jsons = [p for p in files if p.suffix.lower() == SCENE_SUFFIX]
    if not vols and (jsons or not models):
        return None

    def listing(paths: list[Path]) -> str:
        return ", ".join(p.relative_to(folder).as_posix() or "." for p in paths[:4]) + (
            ", ..." if len(paths) > 4 else ""
        )

    if vols:
        nrrds = [p for p in vols if p.name.lower().endswith(".nrrd")]
        if nrrds:
            if len(vols) > 1:
                raise SceneError(
                    f"{where} holds {len(vols)} volume files with a .nrrd ({listing(vols)}): "
                    "zip one 3D Slicer segmentation alone"
                )
            return nrrds[0]
        if len(vols) == 1:
            return vols[0]  # one label map (a multi-label NIfTI)
        found = sorted({p.parent for p in vols})
    else:
        found = sorted({p.parent for p in models})
    if len(found) > 1:
        what = "NIfTI masks" if vols else "models"
        raise SceneError(
            f"{where} holds {what} in {len(found)} folders ({listing(found)}): zip one "
            + ("TotalSegmentator output folder" if vols else "folder of models")
        )
    return found[0]


def looks_like_label_table(doc: Any) -> bool:
    """Whether a JSON document is a label table ``{"1": "kidney_left", ...}`` (whole-number
    keys), not a scene."""
    return (
        isinstance(doc, dict)
        and bool(doc)
        and all(isinstance(k, str) and k.strip().isdigit() for k in doc)
    )


def read_table(path: Path, where: str) -> dict[int, str]:
    """The label table at ``path`` (the importer's reader and checks), named ``where``
    in its messages; SceneError with one line when it is refused."""
    from portopt_core.imaging.labels import read_label_table

    try:
        return read_label_table(path)
    except InputError as err:
        text = str(err).replace(f"--label-table {path}", f"label table {where}")
        raise SceneError(text.replace(str(path), where)) from None


def _staged_name(name: str) -> str:
    """The uploaded file's name made safe, its volume suffix kept (the importer reads
    the suffix; the imported case's description names the file)."""
    from portopt_core.files import safe_filename

    low = name.lower()
    for suffix in (".seg.nrrd", *VOLUME_SUFFIXES):
        if low.endswith(suffix):
            stem = safe_filename(name[: -len(suffix)]) or "segmentation"
            return stem[:100] + suffix
    raise SceneError(f"{_shown(name)}: not a segmentation volume")


def _zip_stem(name: str) -> str:
    """A zip's name without ``.zip``, made safe for a folder name."""
    from portopt_core.files import safe_filename

    stem = name[: -len(ZIP_SUFFIX)] if name.lower().endswith(ZIP_SUFFIX) else name
    return (safe_filename(stem) or "upload")[:100]


def check_mesh_paths(scene_file: Path, folder: Path) -> None:
    """Refuse a scene of an uploaded case whose mesh paths leave the case folder."""
    try:
        doc = json.loads(scene_file.read_bytes()[: MAX_SCENE_BYTES + 1])
    except (ValueError, OSError):
        return  # not JSON: load_scene says so in its own words
    root = folder.resolve()
    for where, mesh in scene_meshes(doc):
        rel = relative_path(mesh, where)
        target = (scene_file.parent / Path(*rel.parts)).resolve()
        if root != target and root not in target.parents:
            raise SceneError(
                f"{where} {_shown(mesh)} is refused: it leaves the uploaded case's folder"
            )


@dataclass
class Pending:
    """A case being uploaded file by file.

    Attributes:
        folder: its private folder; files: uploaded name → where it waits in the folder.
        scene_name: the scene JSON's upload name (None until one came).
        total: bytes held [B].
    """

    folder: Path
    files: dict[str, Path] = field(default_factory=dict)
    scene_name: str | None = None
    total: int = 0
    label_table: dict[int, str] | None = None
    table_source: str = ""
    #: A ``{"to_base": 4×4}`` JSON and a CT NIfTI uploaded before the segmentation (the
    #: CLI's --to-base and --ct), held for it.
    to_base: tuple[tuple[float, ...], ...] | None = None
    to_base_source: str = ""
    ct: Path | None = None
    ct_source: str = ""


def is_ct_name(name: str) -> bool:
    """Whether an uploaded NIfTI is the CT (the CLI's --ct), by its name: ``ct.nii(.gz)``,
    ``*_ct.nii(.gz)`` or ``ct_*.nii(.gz)`` (TotalSegmentator's masks never are)."""
    low = PurePosixPath(name).name.lower()
    for suffix in (".nii.gz", ".nii"):
        if low.endswith(suffix):
            stem = low[: -len(suffix)]
            return stem == "ct" or stem.endswith("_ct") or stem.startswith("ct_")
    return False


def _take_ct(inside: Path, folder: Path, where: str) -> tuple[Path | None, str]:
    """The CT of an extracted zip (:func:`is_ct_name`), moved out of it into
    ``folder/ct``; (None, "") without one; SceneError if there are several."""
    cts = sorted(p for p in inside.rglob("*") if p.is_file() and is_ct_name(p.name))
    if not cts:
        return None, ""
    if len(cts) > 1:
        shown = ", ".join(p.relative_to(inside).as_posix() for p in cts[:4])
        raise SceneError(f"{where} holds {len(cts)} CT files ({shown}): keep one")
    (folder / "ct").mkdir(mode=0o700, exist_ok=True)
    dest = folder / "ct" / cts[0].name
    os.replace(cts[0], dest)
    return dest, f"{where}: {cts[0].relative_to(inside).as_posix()}"


def _one_json(inside: Path, where: str, test: Any, what: str) -> tuple[Path, str] | None:
    """The one JSON file of an extracted zip whose document passes ``test`` (its path
    and its name in the zip), None without one; SceneError if there are several."""
    found = []
    for p in sorted(q for q in inside.rglob("*") if q.suffix.lower() == SCENE_SUFFIX):
        try:
            doc = json.loads(p.read_bytes().decode("utf-8-sig"))
        except (ValueError, UnicodeDecodeError, OSError):
            continue
        if test(doc):
            found.append(p)
    if not found:
        return None
    if len(found) > 1:
        shown = ", ".join(p.relative_to(inside).as_posix() for p in found[:4])
        raise SceneError(f"{where} holds {len(found)} {what} ({shown}): keep one")
    return found[0], f"{where}: {found[0].relative_to(inside).as_posix()}"


def _take_to_base(inside: Path, where: str) -> tuple[tuple[tuple[float, ...], ...] | None, str]:
    """The ``{"to_base": …}`` JSON of an extracted zip, read and removed from it; (None, "")
    without one; SceneError if there are several or it is not rigid."""
    got = _one_json(inside, where, looks_like_to_base, "registrations")
    if got is None:
        return None, ""
    path, rel = got
    T = read_to_base_json(path, rel)
    path.unlink()
    return T, rel


def looks_like_to_base(doc: Any) -> bool:
    """Whether a JSON document is a registration ``{"to_base": 4×4}`` (the CLI's --to-base)."""
    return isinstance(doc, dict) and set(doc) == {"to_base"}


def read_to_base_json(path: Path, where: str) -> tuple[tuple[float, ...], ...]:
    """The rigid 4×4 of a ``{"to_base": …}`` file, checked as the CLI checks --to-base
    (SceneError naming the upload)."""
    from portopt_core.errors import InputError
    from portopt_core.imaging.registration import read_to_base

    try:
        T = read_to_base(path)
    except InputError as err:
        raise SceneError(str(err).replace(str(path), where)) from None
    return tuple(tuple(float(v) for v in row) for row in T)


@dataclass(frozen=True)
class Outcome:
    """What one uploaded file did.

    Attributes:
        scene: the loaded case (None while waiting, or when refused); error: the one-line
            refusal ("" when not refused); warnings: the reader's repair notes (one line each).
        waiting: mesh files the pending scene still needs; held: the pending files (by name).
        source: how the page names the upload (the zip's or the scene's file name).
        job: a segmentation staged for import (:mod:`app.import_case`), for the helper.
        note: what the page says of a file that waits for another ("" otherwise).
        preview: a segmentation with no tumour: its preview case (provisional tumour) for the
            tumour step, ``job`` kept for the import once the tumour is placed.
    """

    scene: Scene | None = None
    error: str = ""
    waiting: tuple[str, ...] = ()
    source: str = ""
    warnings: tuple[str, ...] = ()
    held: tuple[str, ...] = ()
    job: ImportJob | None = None
    note: str = ""
    preview: Path | None = None


class CaseUploads:
    """Receives uploaded files for the app (thread-safe) and turns them into a case.

    ``root``: the folder that holds the uploaded cases (made private here).
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._lock = threading.Lock()
        self.pending: Pending | None = None
        self._removed_stale = False

    # ------------------------------------------------------------------ public
    def receive(self, name: str, content: bytes) -> Outcome:
        """Take one uploaded file; a loaded case, a wait for more files, or a refusal.

        A refusal drops the pending case only when the file was its scene or a zip (a
        bad mesh file is refused alone; the files already there keep waiting).
        """
        with self._lock:
            try:
                return self._receive(str(name), bytes(content))
            except SceneError as err:
                return Outcome(error=str(err), source=_shown(name))

    def discard(self) -> None:
        """Forget the pending case and remove its folder."""
        with self._lock:
            self._drop_pending()

    def finish_import(self, job: ImportJob, report: dict[str, Any]) -> Outcome:
        """The case an import wrote (``report``: :func:`app.import_case.run_import`'s),
        moved into its content-named folder and read with the command line's reader; or
        the refusal. The job's pending folder is removed either way."""
        with self._lock:
            # A tumour placed in the page and refused: the staged files stay, so that the
            # surgeon can correct the inputs and place it again.
            keep = bool(report.get("error")) and job.tumor_center_ras_mm is not None
            try:
                if report.get("error"):
                    raise SceneError(str(report["error"]))
                if report.get("needs_tumor"):
                    # No tumour: the staged files wait for the tumour step's import.
                    keep = True
                    return Outcome(source=job.upload, job=job, preview=Path(report["preview"]))
                out = job.out_dir
                if not (out / "scene.json").is_file():
                    raise SceneError(f"{job.upload}: the import wrote no scene")
                final = self._root() / f"case-{content_hash(out)}"
                made = not final.exists()
                if made:
                    os.replace(out, final)
                try:
                    scene = load_scene(final / "scene.json")
                except SceneError as err:
                    if made:
                        shutil.rmtree(final, ignore_errors=True)
                    raise SceneError(
                        str(err).replace(str(final / "scene.json"), f"{job.upload}: scene.json")
                    ) from None
                return Outcome(scene=scene, source=job.upload, warnings=tuple(scene.warnings()))
            except SceneError as err:
                return Outcome(error=str(err), source=job.upload)
            finally:
                if not keep:
                    shutil.rmtree(job.work, ignore_errors=True)

    def drop_job(self, job: ImportJob) -> None:
        """Forget a staged import (its pending folder removed)."""
        shutil.rmtree(job.work, ignore_errors=True)

    # --------------------------------------------------------------- internals
    def _root(self) -> Path:
        root = _private_dir(self.root)
        if not self._removed_stale:
            self._removed_stale = True
            now = time.time()
            for p in root.glob(".pending-*"):
                try:
                    if now - os.lstat(p).st_mtime > STALE_PENDING_S:
                        shutil.rmtree(p, ignore_errors=True)
                except OSError:
                    pass
        return root

    def _new_folder(self) -> Path:
        return Path(tempfile.mkdtemp(prefix=".pending-", dir=self._root()))

    def _drop_pending(self) -> None:
        if self.pending is not None:
            shutil.rmtree(self.pending.folder, ignore_errors=True)
            self.pending = None

    def _receive(self, name: str, content: bytes) -> Outcome:
        if "/" in name or "\\" in name or name in ("", ".", "..") or "\0" in name:
            raise SceneError(f"{_shown(name)}: not a file name")
        suffix = PurePosixPath(name).suffix.lower()
        limit = limit_for(name)
        if len(content) > limit:
            raise SceneError(
                f"{_shown(name)} is {len(content):,} bytes, more than the command line's "
                f"limit for a {suffix} file ({limit:,} bytes)"
            )
        if is_volume(name):
            return self._volume_file(name, content)
        if suffix == ZIP_SUFFIX:
            self._drop_pending()  # a zip is a whole case
            folder = self._new_folder()
            staged = False
            try:
                # Extracted under the zip's own name: an imported case's description
                # names its source folder (a zip of loose masks is then "ts_output").
                inside = folder / "in" / _zip_stem(name)
                inside.mkdir(mode=0o700, parents=True)
                unzip_case(content, name, inside)
                # The CLI's --ct and --to-base travel in the zip: taken out before the
                # segmentation is looked for (a CT is no mask, a registration no case).
                ct, ct_source = _take_ct(inside, folder, _shown(name))
                to_base, to_base_source = _take_to_base(inside, _shown(name))
                source = segmentation_in(inside, _shown(name))
                if source is None:
                    if ct is not None or to_base is not None:
                        raise SceneError(
                            f"{_shown(name)} holds a CT or a registration but no "
                            "segmentation to import"
                        )
                    scene_file = find_scene_file(inside, _shown(name))
                    return self._load(inside, scene_file, _shown(name))
                table, table_source = self._zip_table(source, inside, _shown(name))
                staged = True
                job = ImportJob(
                    source, folder, _shown(name), table, table_source, inside,
                    to_base=to_base, to_base_source=to_base_source, ct=ct, ct_source=ct_source,
                )  # fmt: skip
                return Outcome(job=job, source=_shown(name))
            finally:
                if not staged:
                    shutil.rmtree(folder, ignore_errors=True)
        pend = self.pending
        if pend is None:
            pend = self.pending = Pending(self._new_folder())
        if suffix == SCENE_SUFFIX:
            return self._scene_json(pend, name, content)
        return self._mesh_file(pend, name, content)

    def _zip_table(
        self, source: Path, inside: Path, where: str
    ) -> tuple[dict[int, str] | None, str]:
        """The label table beside a zipped multi-label NIfTI (a JSON of the zip that looks
        like one), and its name in the zip; (None, "") without one."""
        if not source.is_file() or source.name.lower().endswith(".nrrd"):
            return None, ""
        got = _one_json(inside, where, looks_like_label_table, "label tables")
        if got is None:
            return None, ""
        path, rel = got
        return read_table(path, rel), rel

    def _volume_file(self, name: str, content: bytes) -> Outcome:
        """A ``.seg.nrrd`` or NIfTI file: staged for import, with the pending label table
        (uploaded just before it) for a NIfTI."""
        if is_ct_name(name):
            return self._ct_file(name, content)
        pend = self.pending
        table, table_source = None, ""
        if pend is not None and not name.lower().endswith(".nrrd"):
            table, table_source = pend.label_table, pend.table_source
        folder = self._new_folder()
        ct, ct_source = None, ""
        try:
            inside = folder / "in"
            inside.mkdir(mode=0o700)
            staged = inside / _staged_name(name)
            _write_new(staged, [content], MAX_VOLUME_BYTES, _shown(name))
            if pend is not None and pend.ct is not None:  # the CT sent before it
                (folder / "ct").mkdir(mode=0o700)
                ct = folder / "ct" / pend.ct.name
                os.replace(pend.ct, ct)
                ct_source = pend.ct_source
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        to_base = pend.to_base if pend is not None else None
        to_base_source = pend.to_base_source if pend is not None else ""
        self._drop_pending()  # a segmentation is a whole case
        job = ImportJob(
            staged, folder, _shown(name), table, table_source, to_base=to_base,
            to_base_source=to_base_source, ct=ct, ct_source=ct_source,
        )  # fmt: skip
        return Outcome(job=job, source=_shown(name))

    def _ct_file(self, name: str, content: bytes) -> Outcome:
        """A CT (by its name, :func:`is_ct_name`): held until the segmentation comes."""
        pend = self.pending
        if pend is None:
            pend = self.pending = Pending(self._new_folder())
        if pend.ct is not None:
            pend.ct.unlink(missing_ok=True)
        spot = pend.folder / ".held" / f"{secrets.token_hex(8)}_{_staged_name(name)}"
        _write_new(spot, [content], MAX_VOLUME_BYTES, _shown(name))
        pend.ct, pend.ct_source = spot, _shown(name)
        return Outcome(
            held=tuple(sorted(pend.files)),
            source=_shown(name),
            note=(
                f"{_shown(name)} received: the CT (the command line's --ct). Now upload the "
                "segmentation made from it; its skin is built from this CT."
            ),
        )

    def _label_table(self, pend: Pending, name: str, content: bytes) -> Outcome:
        """A label table: checked, then held until the multi-label NIfTI comes."""
        spot = pend.folder / ".held" / secrets.token_hex(8)
        _write_new(spot, [content], MAX_SCENE_BYTES, _shown(name))
        try:
            table = read_table(spot, _shown(name))
        finally:
            spot.unlink(missing_ok=True)
        pend.label_table, pend.table_source = table, _shown(name)
        return Outcome(
            held=tuple(sorted(pend.files)),
            source=_shown(name),
            note=(
                f"{_shown(name)} received: a label table of {len(table)} structures. Now "
                "upload the multi-label NIfTI (.nii or .nii.gz) it names; it is imported with "
                "this table."
            ),
        )

    def _hold(self, pend: Pending, name: str, content: bytes) -> None:
        """Keep one uploaded file in the pending folder under a neutral name."""
        old = pend.files.pop(name, None)
        if old is not None:  # the same name again: the newer file wins
            pend.total -= old.stat().st_size
            old.unlink(missing_ok=True)
        if len(pend.files) + 1 > MAX_UPLOAD_FILES:
            raise SceneError(
                f"{_shown(name)}: a case holds at most {MAX_UPLOAD_FILES} files (scene.json, "
                "a skin and up to 16 organ meshes)"
            )
        if pend.total + len(content) > MAX_UPLOAD_BYTES:
            raise SceneError(f"{_shown(name)}: the case would pass {_mib(MAX_UPLOAD_BYTES)} in all")
        spot = pend.folder / ".held" / secrets.token_hex(8)  # not the sender's name
        _write_new(spot, [content], limit_for(name), _shown(name))
        pend.files[name] = spot
        pend.total += len(content)

    def _scene_json(self, pend: Pending, name: str, content: bytes) -> Outcome:
        try:
            doc = json.loads(content.decode("utf-8-sig"))
        except (ValueError, UnicodeDecodeError):
            doc = None
        if looks_like_label_table(doc):
            return self._label_table(pend, name, content)
        if looks_like_to_base(doc):
            spot = pend.folder / ".held" / secrets.token_hex(8)
            _write_new(spot, [content], MAX_SCENE_BYTES, _shown(name))
            try:
                pend.to_base = read_to_base_json(spot, _shown(name))
            finally:
                spot.unlink(missing_ok=True)
            pend.to_base_source = _shown(name)
            return Outcome(
                held=tuple(sorted(pend.files)),
                source=_shown(name),
                note=(
                    f"{_shown(name)} received: a registration (the command line's --to-base). "
                    "Now upload the segmentation; it is placed with this frame."
                ),
            )
        if not scene_meshes(doc):
            # No mesh files (a /1 scene, or not JSON at all): read it as it is, with the
            # command line's reader; the case needs no folder.
            self._drop_pending()
            scene = scene_from_json(content, source=name)
            return Outcome(scene=scene, source=_shown(name), warnings=tuple(scene.warnings()))
        if pend.scene_name is not None and pend.scene_name != name:
            old = pend.files.pop(pend.scene_name, None)
            if old is not None:  # the newer scene replaces it; the meshes keep waiting
                pend.total -= old.stat().st_size
                old.unlink(missing_ok=True)
        try:
            self._hold(pend, name, content)
        except SceneError:
            self._drop_pending()
            raise
        pend.scene_name = name
        return self._try_complete(pend)

    def _mesh_file(self, pend: Pending, name: str, content: bytes) -> Outcome:
        self._hold(pend, name, content)
        if pend.scene_name is None:
            return Outcome(held=tuple(sorted(pend.files)), source=_shown(name))
        return self._try_complete(pend)

    def _try_complete(self, pend: Pending) -> Outcome:
        """Load the pending case if every mesh its scene names has come."""
        assert pend.scene_name is not None
        scene_src = pend.files[pend.scene_name]
        try:
            doc = json.loads(scene_src.read_bytes().decode("utf-8-sig"))
        except (ValueError, UnicodeDecodeError):
            doc = None  # not JSON: the reader below says so in the command line's words
        needed = scene_meshes(doc)
        by_name: dict[str, PurePosixPath] = {}
        for where, mesh in needed:
            rel = relative_path(mesh, where)
            other = by_name.get(rel.name)
            if other is not None and other != rel:
                raise SceneError(
                    f"{where} {_shown(mesh)}: another mesh of this scene has the file name "
                    f"{_shown(rel.name)} ({_shown(other.as_posix())}); upload the case as a .zip"
                )
            by_name[rel.name] = rel
        waiting = tuple(n for n in by_name if n not in pend.files)
        if waiting:
            return Outcome(
                waiting=waiting, source=_shown(pend.scene_name), held=tuple(sorted(pend.files))
            )
        # Every file is here: lay the case out as the scene names it and read it.
        folder = self._new_folder()
        try:
            scene_file = folder / "scene.json"
            os.replace(scene_src, scene_file)
            for n, rel in by_name.items():
                target = folder.joinpath(*rel.parts)
                target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
                os.replace(pend.files[n], target)
            source = _shown(pend.scene_name)
            self._drop_pending()  # whatever the read says, these files are used up
            return self._load(folder, scene_file, source)
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    def _load(self, folder: Path, scene_file: Path, source: str) -> Outcome:
        """Read the laid-out case in its final, content-named folder (see the module)."""
        check_mesh_paths(scene_file, folder)
        final = self._root() / f"case-{content_hash(folder)}"
        made = not final.exists()
        if made:
            os.replace(folder, final)
            folder.mkdir(mode=0o700)  # the caller removes it
        rel = scene_file.relative_to(folder)
        try:
            scene = load_scene(final / rel)
        except SceneError as err:
            if made:
                shutil.rmtree(final, ignore_errors=True)
            # The reader names the file by its path; the page names it as it was uploaded
            # (the private folder's path means nothing to the surgeon).
            raise SceneError(
                str(err).replace(str(final / rel), f"{source}: {rel.as_posix()}")
            ) from None
        return Outcome(scene=scene, source=source, warnings=tuple(scene.warnings()))


# ------------------------------------------------------------ viser's upload toast
#: A refused upload's toast: how long it stays [s], and when after the refusal it is
#: (re)written [s]. viser's client shows "File uploaded successfully." as soon as the
#: server has acknowledged the last part (before the server has looked at the content),
#: from a React effect that runs after the acknowledgement is handled; an update sent in
#: the same websocket batch would be overwritten by it, so it is sent again a moment later.
REFUSED_TOAST_S = 12.0
REFUSED_TOAST_DELAYS_S = (0.0, 0.25, 1.0)


class UploadToasts:
    """Turns viser's "File uploaded successfully." toast of a refused upload into the
    refusal.

    viser 1.1.1's upload button acknowledges every part of a file as it comes, and its
    client shows the success toast (notification id ``"upload-" + transfer uuid``) when
    the last acknowledgement arrives: the server cannot hold it back until the content
    is checked (a button whose last part is not acknowledged stays disabled). What viser
    allows is to update that notification by its id: this watches the button's
    transfers (``FileTransferStartUpload``: their uuid, file name and tab) and
    :meth:`refused` rewrites the tab's toast of that file as "<file> refused" with the
    reason, in red (a toast already closed stays closed: the Case panel says it too).
    """

    def __init__(self, server: Any, upload: Any) -> None:
        from viser import _messages

        self._messages = _messages
        self._server = server
        self._uuid = upload._impl.uuid
        self._lock = threading.Lock()
        #: client id → [(file name, transfer uuid)], the latest last (a few kept).
        self._sent: dict[int, list[tuple[str, str]]] = {}
        server.gui._websock_interface.register_handler(
            _messages.FileTransferStartUpload, self._started
        )

    def _started(self, client_id: int, message: Any) -> None:
        if message.source_component_uuid != self._uuid:
            return
        with self._lock:
            sent = self._sent.setdefault(client_id, [])
            sent.append((str(message.filename), str(message.transfer_uuid)))
            del sent[:-8]

    def transfer_of(self, client_id: int, name: str | None = None) -> str | None:
        """The uuid of the tab's latest upload (of the file ``name``, if given)."""
        with self._lock:
            for sent_name, tid in reversed(self._sent.get(client_id, [])):
                if name is None or sent_name == name or name.startswith(f"{sent_name}:"):
                    return tid
        return None

    def refused(self, client: Any, name: str | None, why: str) -> bool:
        """Rewrite ``client``'s toast of its upload ``name`` (None: its latest) as
        refused, with ``why``. Returns whether there was such an upload to rewrite."""
        if client is None:
            return False
        tid = self.transfer_of(int(client.client_id), name)
        if tid is None:
            return False
        m = self._messages
        props = m.NotificationProps(
            title=f"{_shown(name or 'The file')} refused",
            body=why,
            loading=False,
            with_close_button=True,
            auto_close_seconds=REFUSED_TOAST_S,
            color="red",
        )
        message = m.NotificationUpdateMessage(f"upload-{tid}", props)

        def send() -> None:
            with contextlib.suppress(Exception):  # the tab has gone: nothing to rewrite
                client._websock_connection.queue_message(message)

        for delay in REFUSED_TOAST_DELAYS_S:
            if delay <= 0.0:
                send()
            else:
                t = threading.Timer(delay, send)
                t.daemon = True
                t.start()
        return True
