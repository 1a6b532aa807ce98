"""The portopt browser app: plan a case in the page.

``serve(scene)`` starts a viser server (127.0.0.1 unless asked otherwise) and returns an
:class:`App`: the case in 3D, the permitted region on the skin, the grid + resilience search
in worker processes, ports coloured as results arrive, a port's replay and its export as
``portopt.port/1``. Threads: viser's callbacks only record intent under ``App.lock``; one
thread waits for the search's workers; recorded simulations and reach checks go to one
helper process; a UI loop redraws what changed a few times a second; the replay has its
own thread. docs/method.md, ``app/server.py``.
"""

from __future__ import annotations

import contextlib
import hashlib
import html
import ipaddress
import json
import socket
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import viser

from portopt_core import __version__
from portopt_core.case.body import BODY_COLOR
from portopt_core.case.io import default_scene
from portopt_core.case.scene import Scene, scene_from_dict
from portopt_core.errors import InputError, PortOptError, SceneError
from portopt_core.files import safe_filename
from portopt_core.outputs.colours import (
    BY_LABEL,
    COLLISION_RGB,
    INFEASIBLE_RGB,
    MEASURES,
    NO_VALUE_RGB,
    ORGAN_RGB,
    PENDING_RGB,
    colour_bar_html,
    hex_rgb,
    port_colours,
)
from portopt_core.outputs.export import find_port, port_document, search_summary
from portopt_core.outputs.figures import empty_figure, grid_map, step_curves
from portopt_core.outputs.slicer import slicer_markups
from portopt_core.search import Key, key, process_executor, run_search, stop_executor
from portopt_core.search.bases import base_scene
from portopt_core.search.resilience import neighbours
from portopt_core.search.store import ResultStore, default_store_path, open_case
from portopt_core.signals import StopRequest, exit_now, signal_name

from . import serve_log, worker
from .anatomy_view import has_meshes, organ_infos
from .base_markers import BaseMarkers
from .case_editor import CaseEditor
from .clearance import (
    CLEAR_RGB,
    INSIDE_RGB,
    NEAR_RGB,
    collision_infeasible,
    port_link_margins,
    scene_margin,
)
from .clearance_view import CAPSULE_RGB
from .import_case import CaseImporter
from .markers import BEST_PLAIN_RGB, BEST_RGB, SELECTED_RGB, PortMarkers
from .messages import case_changes
from .messages import plain as plain_words
from .organ_list import OrganList
from .page import set_page_title, skip_idle_frames
from .plots import guard_plotly
from .port_panel import port_html
from .region import PATCH_RGB, RegionEditor
from .replay import NEAREST_RGB, PHASE_RGB, RCM_RGB, Replay
from .scene_view import (
    CONTOUR_RGB,
    EXTRAPOLATED_RGB,
    KIDNEY_RGB,
    PLANE_RGB,
    TORSO_RGB,
    TUMOUR_RGB,
    CaseView,
    RobotView,
)
from .search_panel import (
    SearchPanel,
    SearchRunner,
    base_grid_axes,
    best_note,
    case_stale,
    colour_bar_note,
    no_resilient_text,
    plan_text,
    port_notes,
    refined_text,
    run_blocker,
    sentence,
    stale_reason,
)
from .state import SearchState, base_of
from .stored_cases import StoredCases
from .upload import CaseUploads
from .viewers import Viewers

BRAND_RGB = (0, 122, 140)
UI_PERIOD_S = 0.25
PLOTLY_CONFIG = {"displayModeBar": False, "responsive": True}
#: The choices of the "Export format" dropdown: what `portopt export` writes without
#: and with `--format slicer`.
EXPORT_FORMATS = ("portopt port JSON", "3D Slicer markups (.mrk.json)")
MAP_PERIOD_S = 1.5
#: While a search runs, the ports' colours and rings are redrawn at most this often [s]
#: (docs/performance.md, "The page's cost"); at once otherwise.
PORTS_PERIOD_S = 2.0
#: How long the helper's running job (a replay, a reach check, its warm-up) may take to
#: finish when the app stops [s]; then the helper is terminated (the result would not
#: be shown any more: this only spares a job about to end).
HELPER_GRACE_S = 0.5


_hex = hex_rgb


def _reach_hash(scene: Scene) -> str:
    """What the reach of a port depends on: everything but the region."""
    doc = scene.to_dict()
    doc.pop("region", None)
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def stored_case_error(message: str) -> str:
    """The ``Stored cases`` line for a case that cannot be reopened (HTML, escaped).

    A /2 case names its mesh files by absolute path and sha256: a file moved, deleted or
    edited since makes it unreadable, and the line says what to do about it.
    """
    text = f"Cannot open this case: {html.escape(message)}"
    if ".mesh " in message:
        text += (
            "<br>The case's mesh files are not as they were when it was stored (moved, "
            "deleted or changed): put them back, or load the case again with its meshes "
            "(<i>Case → Load scene JSON</i>); its stored results stay in the store."
        )
    return text


def _base_note(base: dict[str, Any], scene: Scene) -> str:
    """The selected pair's robot base, and where to dock it, above the port's numbers."""
    from portopt_core.outputs.docking import docking, docking_words

    o = base["offset"]
    words = docking_words(docking(scene, base["xyz_m"], base["rpy_deg"]))
    return (
        "<div style='font-size:0.8em;padding:2px 4px;color:#333'>Robot base: moved "
        f"dx {o['dx_m'] * 100:+.0f} cm, dy {o['dy_m'] * 100:+.0f} cm, yaw "
        f"{o['dyaw_deg']:+g}° from the case's. {html.escape(words)}</div>"
    )


def _url(host: str, port: int) -> str:
    """The address to open on this machine [http URL] for a server bound to ``host``."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:  # a name ("localhost", "planner.local") or "" (every interface)
        return f"http://{host or '127.0.0.1'}:{port}"
    if ip.is_unspecified:  # bound to every interface: this machine reaches it on loopback
        return f"http://{'[::1]' if ip.version == 6 else '127.0.0.1'}:{port}"
    return f"http://[{ip}]:{port}" if ip.version == 6 else f"http://{ip}:{port}"


#: A tab's canvas narrower than this [px] gets the one-column legend, this wide [px];
#: one shorter than this [px] starts with the legend minimised.
LEGEND_WIDE_CANVAS_PX = 900
LEGEND_NARROW_PX = 250
LEGEND_MIN_CANVAS_HEIGHT_PX = 560


def legend_html(columns: int = 2, scene: Scene | None = None) -> str:
    """The legend of the 3D view (same colours as the drawing), in 1 or 2 columns.

    For a case with mesh organs every organ is named with its own colour, in the page's
    words; with a skin mesh the patient line says the ports lie on it.
    """

    def sw(rgb, shape="■") -> str:
        return (
            f"<span style='color:{_hex(rgb)};font-size:1.1em;"
            f"text-shadow:0 0 1px #777'>{shape}</span>"
        )

    def dot(rgb) -> str:
        return sw(rgb, "●")

    if scene is not None and scene.skin is not None:
        body = [
            f"{sw(BODY_COLOR)} patient's skin (mesh): the ports lie on it",
            f"{sw(TORSO_RGB)} torso cylinder: its axis gives z and α",
        ]
        if scene.skin.scanned_z_m is not None:
            body.append(
                f"{sw(EXTRAPOLATED_RGB, '▦')} skin extrapolated beyond the short scan (its end "
                "slices swept): ports there are a guess, organs beyond unknown"
            )
    else:
        body = [
            f"{sw(BODY_COLOR)} patient (translucent skin) on the table",
            f"{sw(TORSO_RGB)} torso cylinder = the search's body model",
        ]
    if scene is not None and has_meshes(scene):
        organs = [
            f"{dot(o.colour)} {html.escape(o.label)}" + ("" if o.kind == "mesh" else " (sphere δ)")
            for o in organ_infos(scene)
        ]
        organ_items = ["organs to avoid: " + " ".join(organs)]
    else:
        organ_items = [f"{dot(KIDNEY_RGB)} kidneys: bounding spheres δ (avoid)"]
    items = [
        *body,
        f"{sw(PATCH_RGB)} permitted region; drag its two handles",
        *organ_items,
        f"{dot(TUMOUR_RGB)} tumour {sw(CONTOUR_RGB, '━')} contour to cut "
        f"{sw(PLANE_RGB)} cutting plane",
        f"{sw((245, 120, 0))} robot: KUKA LBR iiwa 14 + Micro-IGES",
        f"ports: {dot(PENDING_RGB)} to simulate {dot(INFEASIBLE_RGB)} infeasible "
        f"{dot(COLLISION_RGB)} robot collides {dot(ORGAN_RGB)} tool crosses an organ "
        f"{dot(NO_VALUE_RGB)} no F*",
        f"rings: {sw(BEST_RGB, '◯')} best F* {sw(BEST_PLAIN_RGB, '◯')} best F "
        f"{sw(SELECTED_RGB, '◯')} selected",
        "tip path: "
        + " ".join(f"{sw(PHASE_RGB[n], '━')} {n}" for n in ("insert", "orient", "cut")),
        f"{dot(RCM_RGB)} RCM point {sw(NEAREST_RGB, '→')} nearest tool point, v_rep",
        f"robot ↔ table/body closest points: {sw(CLEAR_RGB, '━')} clear "
        f"{sw(NEAR_RGB, '━')} < margin {sw(INSIDE_RGB, '━')} inside · "
        f"{sw(CAPSULE_RGB, '▮')} collision capsules",
    ]
    cells = "".join(f"<div>{t}</div>" for t in items)
    cols = "1fr 1fr" if columns == 2 else "1fr"
    return (
        f"<div class='portopt-legend' style='display:grid;grid-template-columns:{cols};"
        f"column-gap:10px;font-size:0.72em;line-height:{1.5 if columns == 2 else 1.3};"
        f"padding:2px 6px'>{cells}</div>"
        "<div style='font-size:0.72em;color:#555;padding:2px 6px 4px 6px'>World = robot base "
        "frame, z up, metres · port (z, α): z along the torso axis (+ to the head), α around "
        "it (90° top, 180° the flank facing the robot).</div>"
    )


class App:
    """The running page. Tests use ``server``, ``state``, the GUI handles and the helpers."""

    def __init__(
        self,
        scene: Scene,
        host: str = "127.0.0.1",
        port: int = 8080,
        workers: int | None = None,
        test_mode: bool = False,
        store_path: str | Path | None = None,
    ) -> None:
        self.lock = threading.RLock()
        # Serialises starting searches and changing the case (taken before ``lock``).
        self._run_lock = threading.RLock()
        self.scene = scene
        self.test_mode = test_mode
        self.store_path = Path(store_path) if store_path is not None else default_store_path()
        # The default store's folder may not exist yet on a fresh machine.
        self.store_path.parent.mkdir(parents=True, exist_ok=True)
        self._cases_dirty = True
        self._opened_run: int | None = None  # run id of a case reopened from the store
        serve_log.install()  # a port probe is one quiet line, not 30 of traceback
        self.server = viser.ViserServer(host=host, port=port, label="portopt", verbose=False)
        self.url = _url(host, self.server.get_port())
        self.state = SearchState()
        self.selected: Key | None = None
        self._closing = False
        self._version_drawn = -1
        self._dirty = threading.Event()
        self._map_dirty = True
        self._map_t = 0.0
        # The ports' 3D state to draw (see _maybe_ports) and when it was last drawn [s].
        #: (colours, sizes, best, best plain, resilient, the optima labels' tail)
        self._ports_view: (
            tuple[np.ndarray, np.ndarray, Key | None, Key | None, bool, str] | None
        ) = None
        self._ports_t = 0.0
        self._ports_first = -1  # the run whose first results have been drawn
        self._reach: dict[Key, str] = {}
        self._reach_hash = ""
        self._reach_pending: Future | None = None
        self._replays: OrderedDict[tuple[str, Key, bool], dict[str, Any]] = OrderedDict()
        #: The controller of the last search (and so of the replays): avoidance rows on.
        self.avoidance = False
        self._replay_future: Future | None = None
        self._replay_pending: Key | None = None
        # Spawned (safe with the server's threads), with process_executor's default
        # initializer (init_child): it ignores Ctrl-C and leaves when this process is gone.
        self.helper = process_executor(1)
        self.helper.submit(worker.warm_up)
        # Uploaded cases (a scene with its meshes) live next to the store, privately.
        self.uploads = CaseUploads(self.store_path.with_name(self.store_path.stem + "-cases"))

        self._setup_look()
        self.case_view = CaseView(self.server)
        self.case_view.set_torso_visible(scene.skin is None)  # see "Show torso cylinder"
        self.case_view.draw(scene)
        self.robot_view = RobotView(self.server, scene)
        #: The base offset the robot stands at in the view (None: the case's own base).
        self._robot_base: tuple[float, float, float] | None = None
        self.markers = PortMarkers(self.server, self.select)
        self.base_markers = BaseMarkers(self.server, self._on_base_click)
        self.runner = SearchRunner(
            self.state, workers, self._on_search_event, store_path=self.store_path
        )
        self._build_gui()
        # A segmentation upload is imported in the helper process (app/import_case.py).
        self.importer = CaseImporter(self.helper, self.uploads, self.case.import_done)
        self.case.on_import = self.importer.start
        self.markers.set_ports(scene, [key(z, a) for z, a in scene.region.ports()])
        self._request_reach()
        self._dirty.set()
        self._ui_thread = threading.Thread(target=self._ui_loop, name="portopt-ui", daemon=True)
        self._ui_thread.start()

    # ================================================================ building
    def _setup_look(self) -> None:
        s = self.server
        s.gui.configure_theme(
            control_width="large",
            dark_mode=False,
            show_logo=False,
            show_share_button=False,
            brand_color=BRAND_RGB,
        )
        s.gui.set_panel_label("portopt — port planner")
        set_page_title(s)  # the tab says "portopt", not viser's "Viser"
        guard_plotly(s)  # before any plot: see app/plots.py
        skip_idle_frames(s)  # an idle page draws nothing: see app/page.py
        # The default HDRI freezes software WebGL for seconds: plain lights instead.
        s.scene.configure_environment_map(None)
        s.scene.configure_default_lights(False)
        s.scene.set_up_direction("+z")
        s.scene.add_light_ambient("/lights/ambient", intensity=0.9)
        s.scene.add_light_hemisphere(
            "/lights/hemi", sky_color=(255, 255, 255), ground_color=(120, 120, 130), intensity=0.7
        )
        s.scene.add_light_directional("/lights/key", intensity=1.6, position=(-1.0, -1.5, 2.5))
        s.scene.add_light_directional("/lights/fill", intensity=0.6, position=(1.5, 1.0, 1.5))
        self.set_home_camera()

        self.viewers = Viewers(s)
        self.legends: dict[int, Any] = {}  # client id -> that tab's legend panel
        # client id -> (that tab's legend HTML handle, its layout state)
        self._legend_html: dict[int, tuple[Any, dict[str, str]]] = {}
        #: ids of the tabs whose connect callback has run to its end
        self.ready_clients: set[int] = set()

        @s.on_client_connect
        def _(client: viser.ClientHandle) -> None:
            self._camera_to(client)
            self.viewers.connect(client)
            self._legend_for(client)
            # Last: a tab counts as ready once its camera, viewer and legend are set (viser
            # lists a client before it runs this callback).
            self.ready_clients.add(client.client_id)

        @s.on_client_disconnect
        def _(client: viser.ClientHandle) -> None:
            self.ready_clients.discard(client.client_id)
            self.viewers.disconnect(client)
            self.legends.pop(client.client_id, None)
            self._legend_html.pop(client.client_id, None)

    def home_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, look-at) [m] of the initial view: from the foot end, robot side."""
        t = self.scene.torso
        target = t.center_m + np.array([-0.08, 0.0, 0.0])
        pos = target + np.array([-0.42, -0.85, 0.8])
        return pos, target

    def set_home_camera(self) -> None:
        pos, target = self.home_camera()
        cam = self.server.initial_camera
        cam.position = tuple(pos)
        cam.look_at = tuple(target)
        cam.up = (0.0, 0.0, 1.0)
        cam.fov = np.radians(45.0)

    def _camera_to(self, client: viser.ClientHandle) -> None:
        pos, target = self.home_camera()
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = tuple(pos)
        client.camera.look_at = tuple(target)

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.add_html(
            "<div style='font-size:0.8em;line-height:1.4;padding:2px 4px 4px 4px;color:#333'>"
            "<b style='font-size:1.15em;color:#007a8c'>Insertion-port planner</b><br>"
            "① Set the <b>permitted region</b> on the skin (drag the handles or the sliders). "
            "② <b>Run search</b>: every candidate port is simulated; colours arrive live. "
            "③ Click a port to see its numbers and replay the robot. "
            "④ <b>Export port</b> saves it for navigation.</div>"
        )
        with gui.add_folder("Permitted region"):
            self.region = RegionEditor(self.server, self.scene, self._on_region, self.lock)
        with gui.add_folder("Search"):
            self.search_panel = SearchPanel(self.server)
        with gui.add_folder("Results"):
            self.colour_by = gui.add_dropdown(
                "Colour by",
                [m.label for m in MEASURES],
                initial_value=MEASURES[0].label,
                hint="Which score colours the ports and the map.",
            )
            self.colour_bar = gui.add_html(colour_bar_html(None, MEASURES[0]))
            self.select_best = gui.add_button(
                "Select best",
                icon=viser.Icon.STAR,
                disabled=True,
                hint="Select the resilient optimum (min F*); the plain one if none is resilient.",
            )
            self.select_refined = gui.add_button(
                "Select refined optimum",
                icon=viser.Icon.FOCUS_2,
                disabled=True,
                hint="Select the optimum of the 1 cm / 1° refinement (tick Refine before "
                "Run search): a port between the grid's, to see, replay and export.",
            )
            self.download_search = gui.add_button(
                "Download search JSON", icon=viser.Icon.FILE_DOWNLOAD, disabled=True
            )
            self.download_report = gui.add_button(
                "Download report",
                icon=viser.Icon.REPORT,
                disabled=True,
                hint="A printable case report (HTML, opens offline): the case, the region, "
                "the Fig. 6 maps, Table I and the selected port (the best one if none is "
                "selected), with its per-step curves and a 3D view.",
            )
        with gui.add_folder("Selected port"):
            self.port_info = gui.add_html(
                port_html(
                    None,
                    None,
                    rank=(None, 0),
                    is_best=False,
                    is_best_plain=False,
                    resilience=True,
                    source="",
                )
            )
            self.export_format = gui.add_dropdown(
                "Export format",
                EXPORT_FORMATS,
                initial_value=EXPORT_FORMATS[0],
                hint="portopt.port/1 JSON for navigation, or 3D Slicer markups (.mrk.json: "
                "the port, the tumour centre, the RCM, the insertion line and the tip path, "
                "in LPS mm; the image frame when the case came from an image).",
            )
            self.export = gui.add_button(
                "Export port",
                icon=viser.Icon.DOWNLOAD,
                disabled=True,
                hint="Download this port in the export format above.",
            )
            self.replay = Replay(self.server, self._pose_robot, autoplay=not self.test_mode)
            self.curves = gui.add_plotly(
                empty_figure("Select a port to see c, δ, s per step."),
                aspect=1.0,
                config=PLOTLY_CONFIG,
            )
        with gui.add_folder("Map (Fig. 6)"):
            self.map = gui.add_plotly(
                empty_figure("Run a search to see the map."), aspect=0.85, config=PLOTLY_CONFIG
            )
        self.organs = OrganList(self.server, self.scene, self.set_organ_visible)
        with gui.add_folder("Stored cases", expand_by_default=False):
            self.stored = StoredCases(self.server, self.store_path, self.open_stored_case)
        case_folder = gui.add_folder("Case", expand_by_default=False)
        self.case = CaseEditor(
            self.server,
            case_folder,
            self.scene,
            self.set_case,
            default_scene,
            self.lock,
            current=lambda: self.scene,  # edits keep the region in effect
            uploads=self.uploads,
        )
        with gui.add_folder("View", expand_by_default=False):
            self.skin = gui.add_slider("Skin opacity", 0.0, 1.0, 0.05, self.case_view.skin_opacity)
            # With a skin mesh the ports lie on the skin: the cylinder is only the frame
            # of (z, α), hidden at first (it would cut through the skin).
            self.show_torso = gui.add_checkbox("Show torso cylinder", self.scene.skin is None)
            self.home = gui.add_button("Reset camera", icon=viser.Icon.HOME)
            gui.add_html(
                f"<div style='font-size:0.72em;color:#888;padding:0 4px'>"
                f"portopt {__version__}</div>"
            )
        self.skin.on_update(lambda _e: self.case_view.set_skin_opacity(self.skin.value))
        self.show_torso.on_update(
            lambda _e: self.case_view.set_torso_visible(self.show_torso.value)
        )
        self.home.on_click(lambda e: e.client is not None and self._camera_to(e.client))
        self.search_panel.run.on_click(self._on_run)
        self.search_panel.cancel.on_click(lambda _e: self.cancel_search())
        self.colour_by.on_update(lambda _e: self._touch(map_too=True))
        self.select_best.on_click(self._on_select_best)
        self.select_refined.on_click(self._on_select_refined)
        self.export.on_click(self._on_export)
        self.download_search.on_click(self._on_download_search)
        self.download_report.on_click(self._on_download_report)
        main = gui.main_panel
        main.dock_right()
        main.set_width(410)
        self._track_changes()

    def _legend_for(self, client: viser.ClientHandle) -> None:
        """This tab's legend, floating over the 3D view's bottom-left corner.

        Per tab because its size follows the tab's canvas (re-checked whenever the tab
        reports its camera, which carries the canvas size): two columns where there is
        room, one narrow column on a small canvas (at 1024 px wide a 470 px legend hid
        most of the view), minimised on a short one. The tab can still expand it.
        """
        panel = client.gui.add_panel()
        with panel.add_tab("Legend", viser.Icon.INFO_CIRCLE):
            content = client.gui.add_html(legend_html(columns=2, scene=self.scene))
        panel.float(x=12, y=-12, width=470)
        state = {"mode": "wide"}
        self.legends[client.client_id] = panel
        self._legend_html[client.client_id] = (content, state)

        def fit(_cam=None) -> None:
            w, h = client.camera.image_width, client.camera.image_height
            if w <= 0:
                return
            mode = "wide" if w >= LEGEND_WIDE_CANVAS_PX else "narrow"
            if h < LEGEND_MIN_CANVAS_HEIGHT_PX:
                mode = "short"
            if mode == state["mode"]:
                return
            state["mode"] = mode
            content.content = legend_html(columns=2 if mode == "wide" else 1, scene=self.scene)
            panel.set_width(470 if mode == "wide" else LEGEND_NARROW_PX)
            if mode == "short":
                panel.minimize()

        client.camera.on_update(fit)
        fit()

    def _refresh_legends(self) -> None:
        """Every tab's legend for the current case (its organs, its skin)."""
        for cid, (content, state) in list(self._legend_html.items()):
            with contextlib.suppress(Exception):  # a tab that just left
                content.content = legend_html(
                    columns=2 if state["mode"] == "wide" else 1, scene=self.scene
                )
            if cid not in self.legends:
                self._legend_html.pop(cid, None)

    def _track_changes(self) -> None:
        """Tell every tab which tab made the last change (see app/viewers.py)."""
        v = self.viewers
        # Every input and drag handle of the region editor (whatever it holds).
        for name, h in vars(self.region).items():
            if name.startswith("_"):
                continue
            for one in h if isinstance(h, list) else [h]:
                # Its drag handles report themselves (region.on_user_edit): they are made
                # again for every case.
                if type(one).__module__.startswith("viser._gui_handles"):
                    v.track(one, "changed the region")
        v.track(self.search_panel.run, "started a search")
        v.track(self.search_panel.cancel, "cancelled the search")
        v.track(self.search_panel.resilience, "switched resilience")
        v.track(self.search_panel.avoidance, "switched avoidance")
        v.track(self.colour_by, "changed Colour by")
        v.track(self.select_best, "selected the best port")
        v.track(self.select_refined, "selected the refined optimum")
        v.track(self.skin, "changed the skin opacity")
        v.track(self.show_torso, "toggled the torso cylinder")
        self.markers.on_pick_client = lambda c: v.changed(c, "selected a port")
        self.organs.on_user_edit = v.changed
        self.region.on_user_edit = v.changed
        self.case.on_user_edit = v.changed

    # ================================================================ actions
    def _touch(self, map_too: bool = False) -> None:
        if map_too:
            self._map_dirty = True
            self._map_t = 0.0
        self._version_drawn = -1
        self._ports_t = 0.0  # a change asked for in the page is drawn at once
        self._dirty.set()

    def _on_run(self, event) -> None:
        blocked = run_blocker(self.region, self.case)
        if blocked:  # the button is disabled then; a click racing the redraw lands here
            if event.client is not None:
                event.client.add_notification("Run search is off", blocked, auto_close_seconds=6)
            return
        self.run_search(
            resilience=bool(self.search_panel.resilience.value),
            refine=bool(self.search_panel.refine.value),
            avoidance=bool(self.search_panel.avoidance.value),
        )

    def run_search(
        self, resilience: bool = True, refine: bool = False, avoidance: bool = False
    ) -> int:
        """Start a search of the current region (replacing any previous one); returns its id.

        One search at a time for the whole session: a call while a search runs (this tab
        or another) cancels it and waits for it to stop before the new one starts, so a
        result of the old run never lands in the new run's state. Calls are serialised
        on ``_run_lock`` so that the colour choice, the scene searched and the run that
        wins always belong to the same call.
        """
        with self._run_lock:
            with self.lock:
                scene, why = self.search_scene()
                if why:  # the Run button is off then; a call racing the redraw lands here
                    self._notify("Run search is off", why)
                    return self.state.run_id
                self._colour_for(resilience)
                self.search_panel.run.disabled = True
                self.search_panel.cancel.disabled = False
            # Outside App.lock: stopping the old run may take a second or two and the
            # redraw loop and the other tabs' callbacks must not wait for it.
            self.avoidance = avoidance  # the replays simulate with the search's controller
            run_id = self.runner.start(scene, resilience, refine, avoidance)
            self.base_markers.set_bases(scene)
            self.search_panel.started()
            self._touch(map_too=True)
            return run_id

    def search_scene(self) -> tuple[Scene, str]:
        """(the scene Run search searches, why it cannot run ("" if it can)): the case
        with the candidate bases the Search panel's base inputs ask for."""
        axes = base_grid_axes(self.search_panel)
        if axes is None:
            return self.scene, ""
        try:
            return self.scene.with_base_grid(**axes), ""
        except SceneError as err:
            return self.scene, f"the candidate robot bases: {err}"

    def _searched_case(self) -> Scene | None:
        """The case the last search searched, without its candidate bases (those are the
        Search panel's choice, not an edit of the case): what staleness compares."""
        st = self.state.scene
        if st is None or st.robot.base_grid is None:
            return st
        return base_scene(st, (0.0, 0.0, 0.0))

    def _on_base_click(self, offset: tuple[float, float, float], client: Any) -> None:
        """A click on a candidate base: the robot stands there, its map is shown."""
        self.choose_base(offset)

    def choose_base(self, offset: tuple[float, float, float]) -> bool:
        """Show base ``offset``'s results (its map, the robot standing there; the selected
        port re-simulated from it); False if the last search has no such base."""
        with self.lock:
            if not self.state.set_base(offset):
                return False
            self._place_robot()
            if self.selected is not None:
                self._request_replay(self.selected)
            self._touch(map_too=True)
            return True

    def _place_robot(self) -> None:
        """Stand the robot at the base in view (the case's base without a base grid)."""
        base = self.state.base
        if base == self._robot_base:
            return
        self._robot_base = base
        placed = self.scene.robot if base is None else self.scene.robot.at_offset(*base)
        self.robot_view.set_base(placed.base_transform())
        self.base_markers.choose(base)

    def _colour_for(self, resilience: bool) -> None:
        """Colour by a measure the coming results have (no F* without resilience)."""
        if not resilience and BY_LABEL[self.colour_by.value].key == "F_star":
            self.colour_by.value = BY_LABEL["F fitness"].label
        if resilience and BY_LABEL[self.colour_by.value].key == "F":
            self.colour_by.value = MEASURES[0].label

    def open_stored_case(self, case_key: str) -> int | None:
        """Reopen a stored case: its scene (region included) and its results, simulating
        nothing (the engine's ``run_search(..., compute=False)`` assembles the stored runs).

        Returns the run id of the reopened search in :attr:`state`, or None (the reason is
        shown in the ``Stored cases`` folder). Ports the store lacks (a cancelled search,
        runs of another software version) stay unscored; ``Run search`` computes only them.
        """
        with self._run_lock:
            try:
                with ResultStore(self.store_path) as store:
                    info = store.case(case_key)
                scene, runs = open_case(self.store_path, case_key)
            except PortOptError as err:
                self.stored.show(stored_case_error(str(err)), error=True)
                return None
            if info is None:  # removed between the list and the click
                self.stored.show("This case is no longer in the store.", error=True)
                return None
            resilience = info.resilience
            if resilience is None:  # an older store: resilient if every neighbour is there
                grid = [key(z, a) for z, a in scene.region.ports()]
                resilience = all(key(*n) in runs for g in grid for n in neighbours(*g))
            self.set_case(
                scene, "opened from the store", "Showing its stored results (nothing recomputed)."
            )
            with self.lock:
                self.search_panel.resilience.value = resilience
                self._colour_for(resilience)
            run_id = self.state.start(scene, resilience)
            self._opened_run = run_id
            self.search_panel.started()
            try:
                result = run_search(
                    scene,
                    resilience=resilience,
                    store_path=self.store_path,
                    compute=False,
                    on_result=lambda s, d, t: self.state.add(run_id, s, d, t),
                )
            except PortOptError as err:
                self.state.finish(run_id, None, str(err))
                self.stored.show(f"Cannot open this case: {html.escape(str(err))}", error=True)
                return None
            self.state.finish(run_id, result)
            self._cases_dirty = True
            self._touch(map_too=True)
            st = result.stats
            # Not stored and still needed (a location no answer depends on is not missing).
            missing = st["unique_locations"] - st["reused"] - st.get("skipped", 0)
            self.stored.show(
                f"Opened <b>{html.escape(scene.name or 'unnamed case')}</b>: "
                f"{st['reused']} stored simulations shown, {st['simulations']} new"
                + (
                    f"; at most {missing} not stored (Run search computes only those that "
                    "can still change a score)."
                    if missing
                    else "."
                )
            )
            return run_id

    def cancel_search(self) -> None:
        """Stop the running search, whichever tab started it (keeps what finished)."""
        # Under _run_lock: a Cancel pressed while another tab's Run is starting a search
        # cancels that new search, not only the one it replaces.
        with self._run_lock:
            self.runner.cancel()
            self.search_panel.cancel.disabled = True

    def _on_search_event(self, what: str) -> None:
        if what in ("started", "finished"):  # a search records its case in the store
            self._cases_dirty = True
        if what == "finished":
            self._map_dirty = True
            self._map_t = 0.0
        self._dirty.set()

    def _on_region(self, scene: Scene) -> None:
        with self.lock:
            self.scene = scene
            self.markers.set_ports(scene, [key(z, a) for z, a in scene.region.ports()])
            self._request_reach()
            self._touch(map_too=True)

    def set_case(
        self,
        scene: Scene,
        why: str = "changed",
        message: str | None = None,
        keep_results: bool = False,
    ) -> None:
        """Adopt a new case: reach re-checked; a loaded case drops the old results, an
        edit (``keep_results``) keeps them on screen, marked stale until Run search."""
        # _run_lock first: a search being started concurrently is then either cancelled
        # here or starts after this, on the new case; never on the old case afterwards.
        with self._run_lock, self.lock:
            old = self.scene
            was_running = self.state.running
            self.runner.cancel()
            if not keep_results:
                self.state.clear()
            self.scene = scene
            self.selected = None
            self.replay.load(None, np.zeros((0, 3)))
            # The organ list first: it keeps the hidden organs the new case still has.
            self.organs.set_scene(scene)
            self.case_view.hidden = set(self.organs.hidden)
            self.case.hidden = set(self.organs.hidden)
            self.case_view.draw(scene)
            if not np.array_equal(
                old.robot.base_xyz_m, scene.robot.base_xyz_m
            ) or not np.array_equal(old.robot.base_rpy_deg, scene.robot.base_rpy_deg):
                self.robot_view.remove()
                self.robot_view = RobotView(self.server, scene)
            self.region.set_scene(scene)
            self.case.set_scene(scene)
            if (old.skin is None) != (scene.skin is None):
                self.show_torso.value = scene.skin is None  # its callback redraws it
            self._refresh_legends()
            self.markers.set_ports(scene, [key(z, a) for z, a in scene.region.ports()])
            self.markers.mark("selected", scene, None)
            if not keep_results:
                self.base_markers.set_bases(None)
                self._robot_base = None
            self.robot_view.set_q(np.zeros(12))
            self.curves.figure = empty_figure("Select a port to see c, δ, s per step.")
            self._request_reach()
            self._touch(map_too=True)
            if not keep_results and scene != old:
                # A case opened (not an edit, which streams while an organ is dragged):
                # the workers build its Simulators now, so Run search starts at once.
                self.runner.prepare(scene)
        note = " The running search was cancelled." if was_running else ""
        title = "Case " + why
        if keep_results:
            default = (
                "The permitted region is kept. Results on screen are from before the edit "
                "(marked stale): Run search to score the edited case."
            )
            # An edit: name what changed in the page's words, not a field path.
            changes = case_changes(old, scene)
            if changes:
                title = "Case edited: " + changes[0] + (" …" if len(changes) > 1 else "")
        else:
            default = "Results were cleared; the robot's reach is being re-checked."
        self._notify(title, (message or default) + note)

    def set_organ_visible(self, name: str, visible: bool) -> None:
        """Show or hide one organ in the 3D view, with its drag handle (display only)."""
        with self.lock:
            self.case_view.set_organ_visible(name, visible)
            self.case.set_hidden(name, not visible)

    def _on_select_best(self, event) -> None:
        best, plain = self.state.best_pair()
        target = best or plain
        if target is not None and base_of(target) is not None:
            self.choose_base(base_of(target))  # the pair: its base first
        if target is None:
            if event.client is not None:
                event.client.add_notification(
                    "No feasible port yet", "Run a search first.", auto_close_seconds=4
                )
            return
        if best is None and event.client is not None and self.state.resilience:
            why = no_resilient_text(self.state.document) or "every port has an infeasible neighbour"
            event.client.add_notification(
                "No resilient port",
                f"{sentence(why)} Selected the plain optimum (min F).",
                auto_close_seconds=6,
            )
        self.select(key(target["z_m"], target["alpha_deg"]))

    def _on_select_refined(self, event) -> None:
        r = self.state.refined()
        if r is not None:
            self.select(key(r["z_m"], r["alpha_deg"]))

    def select(self, k: Key) -> None:
        """Select port k: show its numbers now, simulate its replay in the helper process."""
        with self.lock:
            self.selected = k
            self.markers.mark("selected", self.scene, k)
            # The replay first: the panel then says "simulating…" while it runs.
            self._request_replay(k)
            self._refresh_port_panel()
            self._map_dirty = True
            self._dirty.set()

    def _replay_scene(self, k: Key) -> Scene:
        st = self.state.scene
        if st is not None and self.state.port(k) is not None:
            # A search over bases: the port at the base in view, simulated from there.
            return st if self.state.base is None else base_scene(st, self.state.base)
        return self.scene

    def _request_replay(self, k: Key) -> None:
        scene = self._replay_scene(k)
        ck = (scene.hash(), k, self.avoidance)
        if ck in self._replays:
            self._show_replay(k, self._replays[ck])
            return
        self.replay.load(None, np.zeros((0, 3)))
        self._replay_pending = k
        self.curves.figure = empty_figure("Simulating this port…")
        fut = self.helper.submit(
            worker.simulate_port, scene.to_dict(), k[0], k[1], avoidance=self.avoidance
        )
        self._replay_future = fut
        fut.add_done_callback(lambda f, ck=ck, k=k, scene=scene: self._replay_done(f, ck, k, scene))

    def _replay_done(self, fut: Future, ck, k: Key, scene: Scene) -> None:
        if self._closing or fut.cancelled():
            return
        try:
            data = fut.result()
        except Exception as err:  # keep serving; say it in the page
            with self.lock:
                if self.selected == k:
                    self.curves.figure = empty_figure(f"Simulation failed: {err}")
            return
        with self.lock:
            self._replays[ck] = data
            while len(self._replays) > 12:
                self._replays.popitem(last=False)
            if self.selected == k and self._replay_scene(k).hash() == scene.hash():
                self._replay_pending = None
                self._show_replay(k, data)

    def _show_replay(self, k: Key, data: dict[str, Any]) -> None:
        scene = self._replay_scene(k)
        centres = np.array([o.center_m for o in scene.organs])
        traj = data.get("trajectory")
        margin = scene_margin(scene)
        self.replay.load(traj, centres, margin, port_link_margins(data.get("summary")))
        if traj is not None:
            title = f"Per step at z {k[0] * 100:+.1f} cm, α {k[1]:g}°"
            self.curves.figure = step_curves(traj, title, margin)
        self._refresh_port_panel()

    def _pose_robot(self, q: np.ndarray) -> None:
        self.robot_view.set_q(q)

    def _refresh_port_panel(self) -> None:
        k = self.selected
        port = self.state.port(k) if k is not None else None
        source = ""
        if port is not None:
            source = "search" if self.state.document is not None else "live search"
            if self._opened_run is not None and self._opened_run == self.state.run_id:
                source = "stored search (reopened)"
        replay = None
        if k is not None:
            replay = self._replays.get((self._replay_scene(k).hash(), k, self.avoidance))
        if port is None and k is not None:
            data = self._replays.get((self.scene.hash(), k, self.avoidance))
            if data is not None:
                port, source = data["summary"], "single run (no search covers this port)"
        best, plain = self.state.best()
        is_best = best is not None and k == key(best["z_m"], best["alpha_deg"])
        is_plain = plain is not None and k == key(plain["z_m"], plain["alpha_deg"])
        refined = self.state.refined()
        is_refined = refined is not None and k == key(refined["z_m"], refined["alpha_deg"])
        from_search = port is not None and not source.startswith("single")
        # The best of an unfinished search, or of a case edited since, is not "the
        # optimum": the note replaces the optimum badges then (search_panel.port_notes).
        notes, optimum_ok = port_notes(
            self.state.snapshot(),
            self.state.completeness(),
            stale_reason(self._searched_case(), self.scene, True) if from_search else "",
            is_best=is_best and self.state.resilience,
            is_plain=is_plain,
        )
        scene = self.state.scene if from_search and self.state.scene is not None else self.scene
        if port is not None and port.get("reason"):
            # The engine's reason in the page's words (an organ by its name, a port off
            # the skin said plainly), the field after it.
            port = {**port, "reason": plain_words(str(port["reason"]), scene)}
        off = self.markers.off_skin.get(k, "") if k is not None else ""
        if port is not None and port.get("position_m") and port.get("direction"):
            from portopt_core.outputs.bedside import bedside, bedside_words

            b = bedside(scene, port["position_m"], port["direction"], port.get("normal"))
            notes += (
                "<div class='portopt-bedside' style='font-size:0.85em;padding:2px 4px'>"
                f"<b>At the bedside:</b> {html.escape(bedside_words(b))}.</div>"
            )
        if port is not None and port.get("base"):
            notes += _base_note(port["base"], self.scene)
        self.port_info.content = notes + port_html(
            k,
            port,
            off_skin=plain_words(off, self.scene) if off else "",
            rank=self.state.rank_of(k) if k is not None else (None, 0),
            is_best=is_best and self.state.resilience and optimum_ok,
            is_best_plain=is_plain and optimum_ok,
            # Ranked "by F*" only when some port has one: without any, the resilient
            # ranking is the plain one (by F), and says so.
            resilience=self.state.resilience and best is not None,
            source="single run" if source.startswith("single") else source,
            pending=self._replay_pending == k,
            is_refined=is_refined and optimum_ok,
            without_avoidance=(replay or {}).get("without_avoidance"),
        )
        exportable = (
            k is not None
            and self.state.document is not None
            and self.state.port(k) is not None
            # Numbers of a case edited since would be exported for the wrong case.
            and not case_stale(self._searched_case(), self.scene)
        )
        self.export.disabled = not exportable

    def export_document(self, k: Key | None = None) -> dict[str, Any] | None:
        """The ``portopt.port/1`` document of port k (default: the selected one), or None."""
        k = k or self.selected
        doc = self.state.document
        if k is None or doc is None:
            return None
        port, is_best = find_port(doc, *k, base=self.state.base)
        # The scene as the search document holds it: exactly what `portopt export` uses.
        scene = scene_from_dict(doc["scene"])
        return port_document(port, scene, is_best, search=search_summary(doc, scene))

    def slicer_document(self, k: Key | None = None) -> dict[str, Any] | None:
        """The 3D Slicer markups of port k (default: the selected one), or None: exactly
        what ``portopt export --format slicer`` writes from the same search."""
        k = k or self.selected
        doc = self.state.document
        if k is None or doc is None:
            return None
        port, is_best = find_port(doc, *k, base=self.state.base)
        return slicer_markups(port, scene_from_dict(doc["scene"]), is_best)

    def _on_export(self, event) -> None:
        k = self.selected
        slicer = self.export_format.value == EXPORT_FORMATS[1]
        try:
            pd = self.slicer_document(k) if slicer else self.export_document(k)
        except Exception as err:
            pd = None
            msg = str(err)
        else:
            msg = "Run a search that includes this port first."
        if pd is None:
            if event.client is not None:
                event.client.add_notification("Nothing to export", msg, auto_close_seconds=5)
            return
        doc = self.state.document
        stem = f"portopt_{doc['scene']['name']}_port_z{k[0]:+.3f}m_a{k[1]:g}deg"
        name = safe_filename(stem + (".mrk.json" if slicer else ".json"))
        data = (json.dumps(pd, indent=2, allow_nan=False) + "\n").encode("utf-8")
        if event.client is not None:
            event.client.send_file_download(name, data, save_immediately=True)

    def _on_download_search(self, event) -> None:
        doc = self.state.document
        if doc is None or event.client is None:
            return
        data = (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode("utf-8")
        name = safe_filename(f"portopt_{doc['scene']['name']}_search.json")
        event.client.send_file_download(name, data, save_immediately=True)

    def report_port(self) -> Key | None:
        """The port a report is made for: the selected one if the search has it, else
        the search's best (resilient, else plain), else None."""
        doc = self.state.document
        if doc is None:
            return None
        if self.selected is not None and self.state.port(self.selected) is not None:
            return self.selected
        best = doc.get("best") or doc.get("best_plain")
        return key(best["z_m"], best["alpha_deg"]) if best else None

    def _on_download_report(self, event) -> None:
        doc = self.state.document
        client = event.client
        if doc is None or client is None:
            return
        k = self.report_port()
        note = client.add_notification(
            "Preparing the report…",
            "Simulating the chosen port and drawing the maps (a few seconds).",
            loading=True,
            with_close_button=False,
            auto_close_seconds=None,
        )
        # In the helper process: the report simulates the port and builds figures, which
        # would hold this process's GIL away from the page for seconds.
        base = self.state.base if k is not None and k == self.selected else None
        fut = self.helper.submit(worker.render_report, doc, k, base)

        def done(f: Future) -> None:
            if self._closing:
                return
            try:
                text = f.result()
            except Exception as err:  # keep serving; say it in the page
                note.title, note.body = "Report failed", str(err)
                note.loading, note.color = False, "red"
                note.with_close_button = True
                return
            name = safe_filename(f"portopt_{doc['scene']['name']}_report.html")
            client.send_file_download(name, text.encode("utf-8"), save_immediately=True)
            note.remove()

        fut.add_done_callback(done)

    # ================================================================ reach
    def _request_reach(self) -> None:
        scene = self.scene
        h = _reach_hash(scene)
        if h != self._reach_hash:
            self._reach = {}
            self._reach_hash = h
        keys = [k for k in (key(z, a) for z, a in scene.region.ports()) if k not in self._reach]
        if not keys:
            self._show_reach()
            return
        self.case.show_reach(
            "<div style='font-size:0.8em;color:#666;padding:0 4px'>"
            "Checking the robot's reach…</div>"
        )
        fut = self.helper.submit(worker.check_reach, scene.to_dict(), keys)
        self._reach_pending = fut
        fut.add_done_callback(lambda f, h=h: self._reach_done(f, h))

    def _reach_done(self, fut: Future, h: str) -> None:
        if self._closing or fut.cancelled():
            return
        try:
            res = fut.result()
        except Exception as err:
            self.case.show_reach(
                f"<div style='color:#c92a2a;font-size:0.8em'>Reach check failed: {err}</div>"
            )
            return
        with self.lock:
            if h != self._reach_hash:
                return
            self._reach.update({key(*k): v for k, v in res.items()})
            self._show_reach()
            self._touch()

    def _show_reach(self) -> None:
        keys = [key(z, a) for z, a in self.scene.region.ports()]
        known = [k for k in keys if k in self._reach]
        ok = sum(1 for k in known if not self._reach[k])
        self.case.show_reach(
            "<div style='font-size:0.8em;padding:0 4px'>Robot reach (reach IK only): "
            f"<b>{ok} of {len(keys)}</b> candidate ports reachable"
            + ("" if len(known) == len(keys) else f" ({len(keys) - len(known)} being checked)")
            + ("; the others are dark grey until simulated." if ok < len(known) else ".")
            + "</div>"
        )

    def unreachable(self, k: Key) -> bool:
        """Whether the reach check (from the case's own base) found port k out of reach;
        False while another base is in view (its reach is the search's)."""
        if self.state.base not in (None, (0.0, 0.0, 0.0)):
            return False
        r = self._reach.get(k)
        return bool(r)

    # ================================================================ UI loop
    def _ui_loop(self) -> None:
        while not self._closing:
            self._dirty.wait(UI_PERIOD_S)
            if self._closing:
                break
            self._dirty.clear()
            if self._cases_dirty:
                self._cases_dirty = False
                try:
                    self.stored.refresh()
                except Exception:  # a locked or vanished store must not stop the redraws
                    import traceback

                    traceback.print_exc()
            try:
                self._redraw()
            except Exception:  # never let the loop die; the page would freeze
                import traceback

                traceback.print_exc()
            time.sleep(UI_PERIOD_S)

    def _redraw(self) -> None:
        with self.lock:
            snap = self.state.snapshot()
            running_changed = snap["running"] != getattr(self, "_was_running", None)
            self._was_running = snap["running"]
            stale = stale_reason(self._searched_case(), self.scene, snap["ports"] > 0)
            to_search, base_why = self.search_scene()
            self.search_panel.show(
                snap,
                blocked=run_blocker(self.region, self.case) or base_why,
                stale=stale,
                plan=plan_text(to_search, bool(self.search_panel.resilience.value)),
                refined=refined_text(self.state.document),
                no_resilient=no_resilient_text(self.state.document),
            )
            if snap["version"] == self._version_drawn and not running_changed:
                self._maybe_ports()
                self._maybe_map()
                return
            self._version_drawn = snap["version"]
            measure = BY_LABEL[self.colour_by.value]
            self._place_robot()  # a finished search over bases shows its best pair's base
            self._colour_bases(measure)
            keys = self.markers.keys
            ports = [self.state.port(k) for k in keys]
            unreach = [self.unreachable(k) for k in keys]
            colours, scale = port_colours(ports, measure, unreach)
            best, plain = self.state.best()
            bk = key(best["z_m"], best["alpha_deg"]) if best else None
            pk = key(plain["z_m"], plain["alpha_deg"]) if plain else None
            scales = np.ones(len(keys), dtype=np.float32)
            for i, (p, u) in enumerate(zip(ports, unreach, strict=True)):
                if (p is not None and not p.get("feasible")) or (p is None and u):
                    # A collision is worth seeing: its crimson disc is less reduced.
                    scales[i] = 0.85 if collision_infeasible(p) else 0.7
            resilient = self.state.resilience
            # A best of an unfinished search, or of a case/region since changed, is not
            # the answer: its label says so.
            tail = (" so far" if best_note(snap, self.state.completeness()) else "") + (
                " (stale)" if stale else ""
            )
            self._ports_view = (colours, scales, bk, pk, resilient, tail)
            if not snap["running"] or running_changed:
                self._ports_t = 0.0  # a search's last results and any edit: at once
            if snap["running"] and snap["ports"] and self._ports_first != snap["run_id"]:
                # A search's first results too: the surgeon sees it working at once (a
                # small search may end within one PORTS_PERIOD_S).
                self._ports_first = snap["run_id"]
                self._ports_t = 0.0
            self._maybe_ports()
            empty = None if scale else colour_bar_note(snap, measure.key, self.state.document)
            self.colour_bar.content = colour_bar_html(scale, measure, empty)
            # Over every base: Select best brings the best pair's base into view.
            self.select_best.disabled = not any(self.state.best_pair())
            self.select_refined.disabled = self.state.refined() is None
            self.download_search.disabled = self.state.document is None
            self.download_report.disabled = self.state.document is None
            self._refresh_port_panel()
            self._map_dirty = True
            self._maybe_map()

    def _colour_bases(self, measure) -> None:
        """Colour the candidate bases by their best port's value of ``measure`` (a scale
        over the bases' optima; white while a base has none)."""
        offsets = self.base_markers.offsets
        if not offsets:
            return
        best = self.state.base_best()
        colours, _scale = port_colours([best.get(o) for o in offsets], measure)
        self.base_markers.set_colours(colours)

    def _maybe_ports(self) -> None:
        """Draw the ports' colours, sizes and optima rings, at most every PORTS_PERIOD_S
        while a search runs (each 3D update makes every tab redraw the whole scene,
        ~0.3–0.8 s of CPU a frame in software WebGL), in one message batch."""
        view = self._ports_view
        now = time.monotonic()
        if view is None or now - self._ports_t < PORTS_PERIOD_S:
            return
        self._ports_view = None
        self._ports_t = now
        colours, scales, bk, pk, resilient, tail = view
        # One batch: the tab applies colours, sizes and rings in the same frame.
        with self.server.atomic():
            self.markers.set_colours(colours, scales)
            self.markers.mark("best", self.scene, bk if resilient else None, f"★ best F*{tail}")
            self.markers.mark(
                "best_plain",
                self.scene,
                pk,
                f"best F{tail}" if (pk != bk or not resilient) else None,
            )
            if pk == bk and resilient:
                self.markers.mark("best_plain", self.scene, None)

    def _maybe_map(self) -> None:
        now = time.monotonic()
        if not self._map_dirty or now - self._map_t < MAP_PERIOD_S:
            return
        self._map_dirty = False
        self._map_t = now
        measure = BY_LABEL[self.colour_by.value]
        st = self.state
        with st.lock:
            ports = dict(st.ports)
            scene = st.scene
        if not ports or scene is None:
            self.map.figure = empty_figure("Run a search to see the map.")
            return
        best, plain = st.best()
        from portopt_core.outputs.colours import make_scale, raw_value

        scale = make_scale(measure, [raw_value(p, measure) for p in ports.values()])
        fig = grid_map(
            scene.region.z_values(),
            scene.region.alpha_values(),
            ports,
            measure,
            scale,
            key(best["z_m"], best["alpha_deg"]) if best and st.resilience else None,
            key(plain["z_m"], plain["alpha_deg"]) if plain else None,
            self.selected,
        )
        self.map.figure = fig

    # ================================================================ misc
    def _notify(self, title: str, body: str) -> None:
        for client in self.server.get_clients().values():
            with contextlib.suppress(Exception):  # a client that just left
                client.add_notification(title, body, auto_close_seconds=5)

    def wait_until(
        self, predicate: Callable[[], bool], timeout: float = 60.0, period: float = 0.1
    ) -> bool:
        """Poll ``predicate`` until it holds (True) or ``timeout`` [s] passes (False)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(period)
        return predicate()

    def stop(self) -> None:
        """Cancel the search, stop the worker processes and threads, then the server.

        Takes a few seconds at most (a stop signal relies on it): the helper process and
        the search's workers are stopped at the same time, each given a moment
        (:data:`HELPER_GRACE_S`, the runner's ``WORKER_GRACE_S``) to finish a running
        job, then terminated. Nothing of value is lost: results are stored by this
        process as they arrive, and a replay or reach check has no use once the page
        closes.
        """
        if self._closing:
            return
        self._closing = True
        self._dirty.set()
        self.importer.close()
        # In parallel with the runner: one after the other, the two graces added up.
        helper = threading.Thread(
            target=self._stop_helper, args=(HELPER_GRACE_S,), name="portopt-stop-helper"
        )
        helper.start()
        self.runner.stop(timeout=30.0)
        self.replay.stop()
        self._ui_thread.join(2.0)
        helper.join()
        self.server.stop()

    def _stop_helper(self, grace_s: float) -> None:
        """Stop the helper process: let a running job finish for ``grace_s``, then kill it."""
        stop_executor(self.helper, grace_s)


def listen_addresses(host: str) -> list[ipaddress.IPv4Address | ipaddress.IPv6Address]:
    """The addresses a server bound to ``host`` listens on, checked to be bindable.

    Resolved as asyncio (and so viser) binds: ``getaddrinfo`` with ``AI_PASSIVE``, every
    address it returns ("" means every interface). Raises :class:`InputError` naming
    ``--host`` when the name does not resolve or an address is not this machine's:
    viser would otherwise retry 1000 ports and then wait forever.
    """
    try:
        infos = socket.getaddrinfo(
            host or None, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )
    except socket.gaierror as err:
        raise InputError(f"--host: cannot resolve {host!r} ({err.strerror})") from err
    out: list[ipaddress.IPv4Address | ipaddress.IPv6Address] = []
    for family, kind, proto, _name, sockaddr in infos:
        ip = ipaddress.ip_address(str(sockaddr[0]).split("%")[0])
        if ip in out:
            continue
        with socket.socket(family, kind, proto) as probe:
            try:
                probe.bind(sockaddr)  # port 0: only asks whether the address is ours
            except OSError as err:
                raise InputError(
                    f"--host: cannot listen on {ip} ({err.strerror}); give an address of "
                    "this machine, e.g. 127.0.0.1"
                ) from err
        out.append(ip)
    return out


def is_loopback_host(host: str) -> bool:
    """True when every address ``host`` binds to is loopback (127.0.0.0/8, ::1)."""
    try:
        addrs = listen_addresses(host)
    except InputError:
        return False
    return bool(addrs) and all(a.is_loopback for a in addrs)


def _endpoint(ip: ipaddress.IPv4Address | ipaddress.IPv6Address, port: int) -> str:
    return f"[{ip}]:{port}" if ip.version == 6 else f"{ip}:{port}"


def exposure_warning(host: str, port: int) -> str:
    """The one line printed when the page is reachable from other machines."""
    where = f"[{host}]:{port}" if ":" in host else f"{host or '*'}:{port}"
    return (
        "portopt app: warning: the page has no login; anyone who can reach "
        f"{where} can see and change the patient case. Keep the default --host 127.0.0.1 "
        "and put an authenticating reverse proxy in front (docs/deployment.md)."
    )


def serve(
    scene: Scene | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    workers: int | None = None,
    block: bool = True,
    test_mode: bool = False,
    store_path: str | Path | None = None,
    stop: StopRequest | None = None,
) -> App:
    """Start the app for ``scene`` (default: the shipped default scene) and print its URL.

    Binds to 127.0.0.1 unless ``host`` says otherwise (not loopback: a warning, the page has no
    login); ``port=0`` picks a free port; ``store_path``: the result store (default
    :func:`portopt_core.search.store.default_store_path`). Raises
    :class:`~portopt_core.errors.InputError` for a host this machine cannot listen on. With
    ``block`` it serves until SIGINT, SIGTERM or SIGHUP, stops cleanly
    (:func:`run_until_stopped`) and returns the stopped app; ``stop``: a
    :class:`~portopt_core.signals.StopRequest` the caller installed (default: ``serve``
    installs one, main thread only). Signal handling in full: docs/method.md, ``app/server.py``.
    """
    own = None
    if block and stop is None:
        stop = own = StopRequest(on_again=exit_now).install()
    try:
        addrs = listen_addresses(host)
        loopback = all(a.is_loopback for a in addrs)
        try:
            app = App(
                scene if scene is not None else default_scene(),
                host=host,
                port=port,
                workers=workers,
                test_mode=test_mode,
                store_path=store_path,
            )
        except Exception:
            if stop is not None and stop.requested:
                # The stop signal also reached the children while the app was being
                # built (a service manager signalling the whole group, a terminal's
                # hang-up): one died of it and its pool broke. That is the stop asked
                # for, not a failure to report; the other children leave with us.
                raise KeyboardInterrupt from None
            raise
        bound = app.server.get_port()  # viser takes the next port when the asked one is busy
        print(
            "portopt app: listening on " + ", ".join(_endpoint(a, bound) for a in addrs),
            flush=True,
        )
        print(f"portopt app: open {app.url}", flush=True)
        print(f"portopt app: result store {app.store_path}", flush=True)
        if not loopback:
            print(exposure_warning(host, bound), file=sys.stderr, flush=True)
        if block:
            assert stop is not None
            run_until_stopped(app, stop)
    finally:
        if own is not None:
            own.restore()
    return app


def run_until_stopped(app: App, stop: StopRequest) -> None:
    """Serve until ``stop`` is requested (a stop signal, see
    :class:`~portopt_core.signals.StopRequest`) or a KeyboardInterrupt arrives, then
    :meth:`App.stop` (search cancelled, every worker process stopped, server stopped).

    Polls the request every 0.5 s [s]: the signal handler only sets a flag, so a signal
    can never interrupt the stop itself half-way.
    """
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:  # SIGINT where no StopRequest was installed
        pass
    finally:
        why = f" ({signal_name(stop.signum)})" if stop.signum is not None else ""
        print(f"portopt app: stopping{why}", flush=True)
        app.stop()
        print("portopt app: stopped", flush=True)
