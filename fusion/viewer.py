"""``fillmass view``: a recording in 3D in the browser (viser).

The scene (world z up, the CCM board frame): the world axes; the table, the plane found in the
depth (:func:`recon.clouds.fit_table_plane`; the calibration's z = 0 is the board, not the
table); each posed view's frustum (OpenCV axes) carrying its rgb, IR or depth image with the
container mask over it; the fused cloud of the posed views (float32, point size in metres,
decimated); each capacity estimator's fitted solid (translucent, one toggle each) and, for a
synthetic set, the true container and filling posed at the shown frame. The side panel: the
recording picker, a frame slider, the layers, capacity per estimator against the annotation,
the filling type and level probabilities, the mass, and each task's status and reason.

:class:`ViewerApp` holds the scene and GUI logic on a :class:`viser.ViserServer` it is given,
so tests drive it headless (set the GUI handles' values, read the scene's node names);
:class:`View` (the subcommand) checks the port, starts the server on 127.0.0.1 unless another
host is asked for, and waits. What the browser gets is viser's own client (its HTTP server
serves that build folder only, rejecting ``..``) and what the app sends over the websocket;
no file of the recording or the results is served.
"""

from __future__ import annotations

import errno
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import tyro

from .ccm import Recording, RecordingError, list_recordings

if TYPE_CHECKING:
    import viser

__all__ = ["View", "ViewerApp", "PortInUseError", "check_port", "start_server", "readable_recordings"]

# Green and blue are the truth's (container, filling); the fits take the other hues.
FIT_COLORS = (("orange", (245, 124, 0)), ("magenta", (216, 27, 96)), ("purple", (142, 36, 170)),
              ("yellow", (251, 192, 45)), ("brown", (121, 85, 72)), ("cyan", (0, 172, 193)))
TRUTH_COLOR = (52, 168, 83)
FILLING_COLOR = (30, 110, 230)


class PortInUseError(OSError):
    """The port asked for is taken."""


def check_port(host: str, port: int) -> None:
    """Raise :class:`PortInUseError` when ``host:port`` cannot be bound (viser would silently
    move to the next port; the user asked for this one)."""
    if port == 0:
        return
    s = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.bind((host, port))
    except OSError as e:
        if e.errno in (errno.EADDRINUSE, errno.EACCES):
            raise PortInUseError(e.errno, f"port {port} on {host} is in use (another viewer or server?): "
                                 "choose another with --port, or --port 0 for any free one") from None
        raise
    finally:
        s.close()


def start_server(host: str = "127.0.0.1", port: int = 8080, *, verbose: bool = False) -> "viser.ViserServer":
    """A viser server bound to ``host:port`` exactly (:class:`PortInUseError` otherwise)."""
    import viser

    check_port(host, port)
    server = viser.ViserServer(host=host, port=port, label="fillmass", verbose=verbose)
    server.request_share_url = _refuse_share  # type: ignore[method-assign]
    if port and server.get_port() != port:  # taken between the check and the bind
        server.stop()
        raise PortInUseError(errno.EADDRINUSE,
                             f"port {port} on {host} was taken while starting: choose another with --port")
    return server


def _fmt_ml(v_m3: float) -> str:
    return f"{v_m3 * 1e6:.1f}" if v_m3 > 0 else "–"


def _bar(p: float, width: int = 10) -> str:
    n = int(round(max(0.0, min(1.0, p)) * width))
    return "█" * n + "░" * (width - n)


_MD_SPECIAL = str.maketrans({c: "\\" + c for c in "\\`*_[](){}<>!|#"})


def _md_escape(s: str) -> str:
    """Text from a file as inert markdown: no links, images or HTML (a results file must not make
    the browser fetch anything), one line."""
    return str(s).translate(_MD_SPECIAL).replace("\n", " ").replace("\r", " ")


def readable_recordings(root: Path):
    """The listing of a CCM root, raising :class:`RecordingError` when it holds no readable
    recording (the first reasons named)."""
    listing = list_recordings(root)
    if not listing.recordings:
        reasons = [str(e) for e in listing.errors[:3]]
        more = f"; and {len(listing.errors) - 3} more" if len(listing.errors) > 3 else ""
        raise RecordingError("-", root, "no readable recording (" + ("; ".join(reasons) or "none found") + more + ")")
    return listing


def _refuse_share(*_args, **_kwargs) -> None:
    # viser's client can ask the server for a public share tunnel; this viewer only serves the
    # interface it was bound to.
    print("fillmass viewer: share-URL request refused (bind another --host to serve beyond this machine)",
          file=sys.stderr)
    return None


class ViewerApp:
    """The viewer's scene and panel on a running viser server.

    Parameters
    ----------
    server : viser.ViserServer
    root : Path
        CCM root.
    results : Path, optional
        Results folder of ``fillmass estimate`` (per-recording JSON) or ``fillmass fuse``.
    recording : str, optional
        Id to show first (default: the first recording).
    max_points : int
        The cloud is decimated to at most this many points.
    stride : int
        Every ``stride``-th depth pixel in each direction goes into the cloud.
    image_width : int
        Width the frustum images are sent at (pixels).
    lighting : {"environment", "lights"}
        viser's image-based lighting (an environment map) or its directional lights only. The
        environment map is prefiltered in the browser: software WebGL (a machine without a GPU,
        headless Chromium) takes tens of seconds over it and shows the scene faded until then.

    Raises
    ------
    fusion.ccm.RecordingError
        When ``root`` is not a CCM root or holds no readable recording.
    """

    def __init__(self, server: "viser.ViserServer", root: str | Path, *, results: str | Path | None = None,
                 recording: str | None = None, max_points: int = 200_000, stride: int = 2,
                 image_width: int = 480, lighting: Literal["environment", "lights"] = "environment") -> None:
        self.server = server
        self.lighting = lighting
        self.root = Path(root)
        self.results = Path(results) if results is not None else None
        if self.results is not None and self.results.is_file():
            self.results = self.results.parent  # the submission CSV given: its cache lies beside it
        self.max_points = int(max_points)
        self.stride = max(1, int(stride))
        self.image_width = int(image_width)
        listing = readable_recordings(self.root)
        self.recordings: dict[str, Recording] = {r.id: r for r in listing.recordings}
        self.bad = {e.recording: str(e) for e in listing.errors}
        self.notes: list[str] = []
        if self.results is not None and not self.results.is_dir():
            self.notes.append(f"results folder {self.results} not found: showing the recordings only")
        self._lock = threading.RLock()
        self._nodes: dict[str, Any] = {}
        self._busy = False
        self._player: threading.Thread | None = None
        self._closed = threading.Event()
        self._fit_toggles: dict[str, Any] = {}
        self._fits_folder = None
        self._cloud_cache: dict[tuple[str, int], Any] = {}
        self.rec: Recording | None = None
        self.truth = None
        self.result = None
        self.plane = None
        self.cloud = None
        self._build_gui()
        first = str(recording) if recording is not None else next(iter(self.recordings))
        if first not in self.recordings and first.isdigit() and f"{int(first):06d}" in self.recordings:
            first = f"{int(first):06d}"  # --id 1 for recording 000001
        if first not in self.recordings:
            self.notes.append(f"recording {first} not in {self.root}: showing {next(iter(self.recordings))}")
            first = next(iter(self.recordings))
        self.gui_recording.value = first
        if self.rec is None or self.rec.id != first:
            self.load(first)

    # ----------------------------------------------------------------------------------------
    # panel

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(38, 99, 176))
        gui.main_panel.dock_right()
        self.server.scene.set_up_direction("+z")
        if self.lighting == "lights":
            self.server.scene.configure_environment_map(None)
            self.server.scene.configure_default_lights(True, cast_shadow=False)
        with gui.add_folder("Recording", order=0):
            ids = tuple(self.recordings)
            self.gui_recording = gui.add_dropdown("recording", ids, initial_value=ids[0])
            self.gui_frame = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
            self.gui_step = gui.add_button_group("step", ("◀ previous", "next ▶"))
            self.gui_play = gui.add_checkbox("play", False, hint="step through the frames (about 2 per second)")
            self.md_summary = gui.add_markdown("")
        with gui.add_folder("Capacity, filling, mass", order=1):
            self.md_capacity = gui.add_markdown("")
            self.md_audio = gui.add_markdown("")
            self.md_tasks = gui.add_markdown("")
        with gui.add_folder("Layers", order=2):
            self.gui_stream = gui.add_dropdown("image", ("rgb", "ir1", "ir2", "depth"), initial_value="rgb",
                                               hint="what the camera frustums show")
            self.gui_masks = gui.add_checkbox("container mask", True, hint="estimated (results) or ground-truth masks")
            self.gui_cameras = gui.add_checkbox("cameras", True)
            self.gui_cloud = gui.add_checkbox("point cloud", True)
            self.gui_cloud_color = gui.add_dropdown("cloud colour", ("image", "view", "height"), initial_value="image",
                                                    hint="the rgb pixel, the camera that saw it, or the height above "
                                                    "the table (0-30 cm)")
            self.gui_point_size = gui.add_slider("point size (m)", min=0.0005, max=0.01, step=0.0005,
                                                 initial_value=0.003)
            self.gui_table = gui.add_checkbox("table plane", True)
            self.gui_truth = gui.add_checkbox("ground truth", True,
                                              hint="the true container and filling (synthetic sets)")
        self._fits_order = 3
        with gui.add_folder("Image", order=4, expand_by_default=False):
            self.gui_image_view = gui.add_dropdown("view", ("c1",), initial_value="c1")
            self.gui_image = gui.add_image(np.zeros((90, 160, 3), np.uint8), format="jpeg")
        with gui.add_folder("Notes", order=5, expand_by_default=False):
            self.md_notes = gui.add_markdown("")

        self.gui_recording.on_update(lambda _: self._guarded(lambda: self.load(self.gui_recording.value)))
        self.gui_frame.on_update(lambda _: self._guarded(lambda: self.show_frame(int(self.gui_frame.value))))
        self.gui_step.on_click(lambda e: self.step(-1 if e.target.value.startswith("◀") else 1))
        self.gui_play.on_update(lambda _: self._start_playing() if self.gui_play.value else None)
        self.gui_stream.on_update(lambda _: self._guarded(self._refresh_images))
        self.gui_masks.on_update(lambda _: self._guarded(self._refresh_images))
        self.gui_image_view.on_update(lambda _: self._guarded(self._update_image_panel))
        self.gui_point_size.on_update(lambda _: self._set_point_size())
        self.gui_cloud_color.on_update(lambda _: self._guarded(self._place_cloud))
        for box, names in ((self.gui_cameras, ("/cameras", "/labels")), (self.gui_cloud, ("/cloud",)),
                           (self.gui_table, ("/table",)), (self.gui_truth, ("/truth",))):
            box.on_update(lambda _, b=box, n=names: self._set_visible(n, b.value))

    def step(self, delta: int) -> None:
        """Move the frame slider by ``delta`` frames, wrapping around."""
        with self._lock:  # waits for a load in progress rather than being dropped by it
            n = getattr(self, "n_frames", 1)
            if n > 1:
                self.gui_frame.value = (int(self.gui_frame.value) + delta) % n

    def _start_playing(self) -> None:
        with self._lock:
            if self._player is not None and self._player.is_alive():
                return
            self._player = threading.Thread(target=self._play, name="fillmass-viewer-play", daemon=True)
            self._player.start()

    def _play(self) -> None:
        while self.gui_play.value and not self._closed.is_set():
            t0 = time.monotonic()
            self.step(1)
            self._closed.wait(max(0.05, 0.5 - (time.monotonic() - t0)))

    def close(self) -> None:
        """Stop the playback thread (the server is the caller's to stop)."""
        self._closed.set()
        if self._player is not None:
            self._player.join(timeout=5)

    def _guarded(self, fn) -> None:
        # GUI callbacks come from viser's thread pool; programmatic updates inside a load must
        # not re-enter it.
        with self._lock:
            if self._busy:
                return
            self._busy = True
            try:
                fn()
            finally:
                self._busy = False

    # ----------------------------------------------------------------------------------------
    # scene nodes

    def node_names(self) -> set[str]:
        """Names of the scene nodes this app placed (for tests and checks)."""
        return set(self._nodes)

    def _put(self, name: str, make) -> Any:
        """Place a node made by ``make()`` under ``name``, removing the one it replaces first (viser
        would supersede it silently, and the stale handle would linger here)."""
        old = self._nodes.pop(name, None)
        if old is not None:
            old.remove()
        handle = make()
        self._nodes[name] = handle
        return handle

    def _drop(self, prefix: str) -> None:
        for name in [n for n in self._nodes if n == prefix or n.startswith(prefix + "/")]:
            self._nodes.pop(name).remove()

    def _set_visible(self, prefixes, visible: bool) -> None:
        with self._lock:
            for name, h in self._nodes.items():
                if any(name == p or name.startswith(p + "/") for p in prefixes):
                    h.visible = bool(visible)

    def _set_point_size(self) -> None:
        h = self._nodes.get("/cloud")
        if h is not None:
            h.point_size = float(self.gui_point_size.value)

    # ----------------------------------------------------------------------------------------
    # loading

    def load(self, rid: str) -> None:
        """Show recording ``rid`` at frame 0 (the previous recording's nodes are removed)."""
        from .viewer_data import read_results, read_truth

        with self._lock:
            was_busy, self._busy = self._busy, True
            try:
                rec = self.recordings[rid]
                self.rec = rec
                self.truth = read_truth(self.root, rid)
                self.result = read_results(self.results, rid) if self.results is not None else None
                self.plane = None
                for prefix in ("/cameras", "/labels", "/cloud", "/table", "/fits", "/truth"):
                    self._drop(prefix)
                if "/world" not in self._nodes:
                    self._put("/world", lambda: self.server.scene.add_frame(
                        "/world", axes_length=0.1, axes_radius=0.003, origin_radius=0.006))
                counts = [rec.frame_count(v, "rgb") for v in rec.views if "rgb" in rec.streams(v)]
                n = max(1, min(counts) if counts else 1)
                self.n_frames = n
                self.gui_frame.max = max(n - 1, 0)
                self.gui_frame.disabled = n <= 1
                self.gui_step.disabled = n <= 1
                self.gui_frame.value = 0
                views = tuple(v for v in rec.views if "rgb" in rec.streams(v)) or ("c1",)
                self.gui_image_view.options = views
                if self.gui_image_view.value not in views:
                    self.gui_image_view.value = views[0]
                self._build_fits()
                self._build_truth()
                self.show_frame(0)
                self._aim_camera()
                self._update_panel()
            finally:
                self._busy = was_busy

    def show_frame(self, k: int) -> None:
        """Show frame ``k`` of the current recording (images, masks, cloud, true pose)."""
        with self._lock:
            self.frame = int(min(max(k, 0), self.n_frames - 1))
            self._place_cameras()
            self._place_cloud()
            self._place_table()
            pose = self.truth.pose(self.frame) if self.truth is not None else None
            if pose is not None:
                from .viewer_data import rotation_wxyz

                for name in ("/truth/container", "/truth/filling"):
                    h = self._nodes.get(name)
                    if h is not None:
                        h.wxyz, h.position = rotation_wxyz(pose[:3, :3]), pose[:3, 3]
            self._update_notes()

    def _frame_image(self, view: str, stream: str) -> tuple[np.ndarray | None, str]:
        from .viewer_data import display_image, overlay_mask, recording_masks

        rec = self.rec
        if stream not in rec.streams(view):
            return None, f"{view}: no {stream} stream"
        try:
            k = min(self.frame, rec.frame_count(view, stream) - 1)
            img = display_image(rec.frame(view, stream, k), stream)
        except RecordingError as e:
            return None, f"{view} {stream}: {e.reason} ({e.path})"
        note = ""
        if self.gui_masks.value:
            imager = "rgb" if stream == "depth" else stream
            mask, source = recording_masks(rec.id, view, imager, self.frame, root=self.root, results=self.results)
            if mask is not None and mask.shape == img.shape[:2]:
                img = overlay_mask(img, mask)
                note = source
            elif mask is not None:
                note = f"mask {mask.shape[::-1]} does not fit the {stream} image {img.shape[1::-1]}"
        return img, note

    def _resized(self, img: np.ndarray, width: int) -> np.ndarray:
        if img.shape[1] <= width:
            return img
        import cv2

        h = int(round(img.shape[0] * width / img.shape[1]))
        return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)

    def _place_cameras(self) -> None:
        from calib.camera import MissingExtrinsicsError

        from .viewer_data import camera_pose_wxyz

        rec, stream = self.rec, self.gui_stream.value
        self._camera_notes: list[str] = []
        placed = set()
        for v in rec.views:
            if v not in rec.rig.views:
                self._camera_notes.append(f"{v}: no calibration, not placed")
                continue
            imager = "rgb" if stream == "depth" else stream
            view = rec.rig[v]
            if imager not in view.intrinsics:
                imager = "rgb"
            try:
                cam = view.camera(imager)
            except MissingExtrinsicsError:
                self._camera_notes.append(f"{v}: no extrinsics (a worn camera), not placed "
                                          "(its frames, if any, are in the Image panel)")
                continue
            img, note = self._frame_image(v, stream)
            if img is None and note:
                self._camera_notes.append(note)
            elif note and not note.startswith(("estimated", "ground")):
                self._camera_notes.append(f"{v}: {note}")
            wxyz, pos = camera_pose_wxyz(cam)
            fy = cam.K[1, 1]
            fov = float(2 * np.arctan2(cam.height / 2, fy))
            name = f"/cameras/{v}"
            h = self._nodes.get(name)
            key = (imager, cam.width, cam.height)
            if h is not None and getattr(h, "_fm_key", None) == key:
                if img is not None:
                    h.image = self._resized(img, self.image_width)
                h.wxyz, h.position = wxyz, pos
            else:
                h = self._put(name, lambda: self.server.scene.add_camera_frustum(
                    name, fov=fov, aspect=cam.width / cam.height, scale=0.1, thickness=0.002,
                    color=(40, 40, 40), image=None if img is None else self._resized(img, self.image_width),
                    format="jpeg", jpeg_quality=85, wxyz=wxyz, position=pos, visible=self.gui_cameras.value))
                h._fm_key = key
                h.on_click(self._look_through)
                self._put(f"/labels/{v}", lambda: self.server.scene.add_label(
                    f"/labels/{v}", v, position=pos, visible=self.gui_cameras.value, anchor="bottom-center"))
            placed.add(v)
        for name in [n for n in self._nodes if n.startswith(("/cameras/", "/labels/"))]:
            if name.rsplit("/", 1)[1] not in placed:
                self._nodes.pop(name).remove()
        self._update_image_panel()

    @staticmethod
    def _look_through(event) -> None:
        """A click on a frustum puts the clicking browser's camera there (as viser's COLMAP
        example does)."""
        frustum = event.target
        clients = [event.client] if event.client is not None else []
        for client in clients:
            client.camera.wxyz = frustum.wxyz
            client.camera.position = frustum.position

    def _refresh_images(self) -> None:
        self._place_cameras()
        self._update_notes()

    def _update_image_panel(self) -> None:
        v = self.gui_image_view.value
        img, note = self._frame_image(v, self.gui_stream.value)
        if img is None:
            img = np.zeros((90, 160, 3), np.uint8)
        self.gui_image.image = self._resized(img, 640)
        self.gui_image.label = f"{v} {self.gui_stream.value}, frame {self.frame}" + (f" ({note})" if note else "")

    def _place_cloud(self) -> None:
        from .viewer_data import fused_cloud

        key = (self.rec.id, self.frame)
        cloud = self._cloud_cache.get(key)
        if cloud is None:
            cloud = fused_cloud(self.rec, self.frame, stride=self.stride, max_points=self.max_points)
            if len(self._cloud_cache) >= 8:
                self._cloud_cache.pop(next(iter(self._cloud_cache)))
            self._cloud_cache[key] = cloud
        self.cloud = cloud
        if self.plane is None and cloud.plane is not None:
            self.plane = cloud.plane
        if not len(cloud.points):
            self._drop("/cloud")
            return
        colors = cloud.colored_by(self.gui_cloud_color.value)
        h = self._nodes.get("/cloud")
        if h is not None and len(h.points) == len(cloud.points):
            h.points, h.colors = cloud.points, colors
        else:  # a new size: a new node, so that points and colours never disagree in the browser
            self._put("/cloud", lambda: self.server.scene.add_point_cloud(
                "/cloud", cloud.points, colors, point_size=float(self.gui_point_size.value),
                point_shape="rounded", precision="float32", visible=self.gui_cloud.value))

    def _container_position(self) -> np.ndarray | None:
        if self.truth is not None and self.truth.pose(self.frame) is not None:
            return self.truth.pose(self.frame)[:3, 3]
        for name, fit in (self.result.estimators.items() if self.result else ()):
            if fit.mesh is not None:
                return np.asarray(fit.mesh.bounds).mean(axis=0)
        return None

    def _place_table(self) -> None:
        from .viewer_data import plane_frame

        if self.plane is None or "/table" in self._nodes:
            return
        near = self._container_position()
        wxyz, origin = plane_frame(self.plane.normal, self.plane.offset, near=near)
        self._put("/table", lambda: self.server.scene.add_grid(
            "/table", width=0.8, height=0.8, cell_size=0.05, section_size=0.25, plane_color=(205, 185, 150),
            plane_opacity=0.2, cell_color=(185, 185, 185), section_color=(120, 120, 120), shadow_opacity=0.0,
            wxyz=wxyz, position=origin, visible=self.gui_table.value))

    def _build_fits(self) -> None:
        gui = self.server.gui
        if self._fits_folder is not None:
            self._fits_folder.remove()
        self._fit_toggles = {}
        self._fits_folder = gui.add_folder("Fitted containers", order=self._fits_order)
        fits = self.result.estimators if self.result is not None else {}
        from .viewer_data import container_points

        seg, seg_note = container_points(self.results, self.rec.id)
        self._seg_note = seg_note
        with self._fits_folder:
            if seg is not None:
                box = gui.add_checkbox("segmented container points (red)", True,
                                       hint="the container's points as fillmass fuse found them")
                self._put("/fits/_segmented", lambda: self.server.scene.add_point_cloud(
                    "/fits/_segmented", seg, (230, 30, 30), point_size=float(self.gui_point_size.value) * 1.3,
                    point_shape="rounded", precision="float32"))
                box.on_update(lambda _, b=box: self._set_visible(("/fits/_segmented",), b.value))
                self._fit_toggles["_segmented"] = box
            if not fits:
                gui.add_markdown("no results (give `--results DIR`)" if self.results is None else
                                 "no estimator results for this recording")
            for i, (name, fit) in enumerate(fits.items()):
                color_name, color = FIT_COLORS[i % len(FIT_COLORS)]
                label = f"{name} ({color_name})" if fit.mesh is not None else f"{name} (no mesh: {fit.mesh_note})"
                box = gui.add_checkbox(label, fit.mesh is not None, disabled=fit.mesh is None,
                                       hint=fit.reason or None)
                self._fit_toggles[name] = box
                if fit.mesh is None:
                    continue
                node = "/fits/" + name.replace("/", "_")
                self._put(node, lambda: self.server.scene.add_mesh_simple(
                    node, np.asarray(fit.mesh.vertices, np.float32), np.asarray(fit.mesh.faces, np.uint32),
                    color=color, opacity=0.6, material="toon3", side="front", visible=True))
                box.on_update(lambda _, b=box, n=node: self._set_visible((n,), b.value))

    def _build_truth(self) -> None:
        t = self.truth
        if t is None or t.poses is None:
            return
        from .viewer_data import rotation_wxyz

        pose = t.pose(0)
        for name, mesh, color, opacity in (("/truth/container", t.container, TRUTH_COLOR, 0.45),
                                           ("/truth/filling", t.filling, FILLING_COLOR, 0.6)):
            if mesh is None:
                continue
            self._put(name, lambda: self.server.scene.add_mesh_simple(
                name, np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32), color=color,
                opacity=opacity, material="toon3", side="front", wxyz=rotation_wxyz(pose[:3, :3]),
                position=pose[:3, 3],
                visible=self.gui_truth.value))

    def _aim_camera(self, distance: float = 0.8) -> None:
        """Point the initial (and the connected browsers') camera at the container."""
        rec = self.rec
        centres = []
        for v in rec.rig.posed_views():
            try:
                centres.append(v.camera("rgb").center)
            except Exception:
                pass
        target = self._container_position()
        if target is None:
            target = np.zeros(3) if self.plane is None else self.plane.normal * self.plane.offset
        # From the side the fixed cameras look from, turned 40 degrees so that the frustums are
        # seen at an angle, 30 degrees above the horizontal, 0.8 m away: the container, the
        # table and the nearest cameras in one view.
        h = np.mean(centres, axis=0)[:2] - target[:2] if centres else np.array([1.0, 1.0])
        az = np.arctan2(h[1], h[0]) + np.radians(40.0)
        elev = np.radians(30.0)
        position = target + distance * np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
        ic = self.server.initial_camera
        ic.position = tuple(float(x) for x in position)
        ic.look_at = tuple(float(x) for x in target)
        for client in self.server.get_clients().values():
            client.camera.position = ic.position
            client.camera.look_at = ic.look_at

    # ----------------------------------------------------------------------------------------
    # text

    def _update_panel(self) -> None:
        from .mass import FILLING_LEVELS, FILLING_TYPES

        rec, res, ann = self.rec, self.result, self.rec.annotation or {}
        posed = [v.name for v in rec.rig.posed_views()]
        lines = [f"**{rec.id}** ({rec.layout}) · {self.n_frames} frame(s) · views {', '.join(rec.views)}"
                 + (f" (posed: {', '.join(posed)})" if len(posed) != len(rec.views) else "")]
        if ann:
            t, lv = int(ann.get("filling type", -1)), int(ann.get("filling level", -1))
            lines.append(f"annotation: container {ann.get('container id', '?')}, "
                         f"{FILLING_TYPES[t] if 0 <= t < 4 else '?'}, {FILLING_LEVELS[lv] if 0 <= lv < 3 else '?'}")
        if self.truth is not None:
            lines.append("ground truth: `_gt` (green: container, blue: filling)")
        if self.results is None:
            lines.append("results: none given (`--results DIR`)")
        elif res is not None and res.source is not None:
            lines.append(f"results: `{res.source.name}`")
        if res is not None and res.problems:
            lines.append(f"**results: {len(res.problems)} problem(s)**: {_md_escape(res.problems[0])}"
                         + (" (more under Notes)" if len(res.problems) > 1 else ""))
        self.md_summary.content = "  \n".join(lines)

        truth_ml = float(ann.get("container capacity", -1)) if ann else -1.0
        rows = ["| estimator | capacity (mL) | vs truth | status |", "|---|---:|---:|---|"]
        for name, fit in (res.estimators.items() if res else ()):
            err = ""
            if fit.capacity > 0 and truth_ml > 0:
                err = f"{(fit.capacity * 1e6 - truth_ml) / truth_ml * 100:+.1f} %"
            rows.append(f"| {_md_escape(name)} | {_fmt_ml(fit.capacity)} | {err} | {_md_escape(fit.status)} |")
        rows.append(f"| **truth** (annotation) | {truth_ml:.1f} | | |" if truth_ml > 0 else "| **truth** | – | | |")
        dims = [(n, f) for n, f in (res.estimators.items() if res else ()) if max(f.width_top, f.height) > 0]
        if dims:
            def mm(v: float) -> str:
                return f"{v * 1e3:.0f}" if v > 0 else "–"

            rows += ["", "| dimensions (mm) | top | bottom | height |", "|---|---:|---:|---:|"]
            rows += [f"| {_md_escape(n)} | {mm(f.width_top)} | {mm(f.width_bottom)} | {mm(f.height)} |"
                     for n, f in dims]
            if ann and float(ann.get("height", -1)) > 0:
                rows.append(f"| **truth** | {float(ann.get('width at the top', -1)):.0f} | "
                            f"{float(ann.get('width at the bottom', -1)):.0f} | {float(ann['height']):.0f} |")
        reasons = [f"- **{_md_escape(n)}**: {_md_escape(f.reason)}" for n, f in (res.estimators.items() if res else ())
                   if f.reason]
        if res is not None and not res.estimators:
            reasons.append("- no capacity estimates in the results")
        self.md_capacity.content = "\n".join(rows) + ("\n\n" + "\n".join(reasons) if reasons else "")

        audio = res.audio if res else {}
        if audio.get("type_proba") and audio.get("level_proba"):
            t_gt = int(ann.get("filling type", -1)) if ann else -1
            l_gt = int(ann.get("filling level", -1)) if ann else -1
            rows = ["| filling | p | |", "|---|---:|---|"]
            for i, p in enumerate(audio["type_proba"][:4]):
                mark = (" ◀ est." if i == audio.get("filling_type") else "") + (" ✓ truth" if i == t_gt else "")
                rows.append(f"| {FILLING_TYPES[i]} | {p:.2f} | `{_bar(p)}`{mark} |")
            rows += ["", "| level | p | |", "|---|---:|---|"]
            for i, p in enumerate(audio["level_proba"][:3]):
                mark = (" ◀ est." if i == audio.get("filling_level") else "") + (" ✓ truth" if i == l_gt else "")
                rows.append(f"| {FILLING_LEVELS[i]} | {p:.2f} | `{_bar(p)}`{mark} |")
            text = "\n".join(rows)
        else:
            text = "filling type and level: not in the results"
        mass = float(res.row.get("Filling mass", -1)) if res and res.row else -1.0
        truth_g = float(ann.get("filling mass", -1)) if ann else -1.0
        mtxt = f"{mass:.1f} g" if mass >= 0 else "not estimated"
        if truth_g >= 0:
            mtxt += f" (truth {truth_g:.1f} g" + (f", {mass - truth_g:+.1f} g)" if mass >= 0 else ")")
        self.md_audio.content = text + f"\n\n**filling mass**: {mtxt}"

        task_lines = []
        if res is not None:
            if res.error:
                task_lines.append(f"- **recording**: failed: {_md_escape(res.error)}")
            for task, st in res.tasks.items():
                if isinstance(st, dict):
                    r = st.get("reason") or ""
                    task_lines.append(f"- **{_md_escape(str(task))}**: {_md_escape(str(st.get('status', '?')))}"
                                      + (f" — {_md_escape(str(r))}" if r else ""))
        self.md_tasks.content = "\n".join(task_lines) or "tasks: no results"

    def _update_notes(self) -> None:
        notes = list(self.notes)
        if self.bad:
            notes += [f"skipped recording {k}: {v}" for k, v in self.bad.items()]
        if self.result is not None:
            notes += self.result.problems
            notes += [f"{n}: no mesh ({f.mesh_note})" for n, f in self.result.estimators.items()
                      if f.mesh is None and f.mesh_note and f.status == "ok"]
        if getattr(self, "_seg_note", ""):
            notes.append(self._seg_note)
        if self.truth is not None:
            notes += self.truth.notes
        if self.cloud is not None:
            notes += self.cloud.notes
            notes.append(f"cloud: {len(self.cloud.points)} of {self.cloud.n_total} points shown")
        if self.plane is not None:
            notes.append(f"table: offset {self.plane.offset * 100:+.1f} cm from the board frame, tilt "
                         f"{self.plane.tilt_deg:.1f}°, rms {self.plane.inlier_rms * 1000:.1f} mm")
        notes += getattr(self, "_camera_notes", [])
        self.problems = notes
        self.md_notes.content = "\n".join(f"- {_md_escape(n)}" for n in notes) or "nothing to report"


@dataclass(frozen=True)
class View:
    """Look at recordings in 3D in the browser: cameras and images, the cloud, the table, the
    fitted containers against the truth, and the estimates."""

    root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="ROOT")]
    """CCM root (a 2021 split folder or a 2020 root)."""
    id: str | None = None
    """Recording to show first (default: the first one)."""
    port: int = 8080
    """Port to serve on (0: any free one)."""
    host: str = "127.0.0.1"
    """Interface to bind; another than 127.0.0.1 lets other machines see the recordings."""
    results: Path | None = None
    """Results folder (fillmass estimate's per-recording JSON, fused masks, meshes)."""
    max_points: int = 200_000
    """Most points of the cloud shown (decimated beyond)."""
    stride: int = 2
    """Every stride-th depth pixel goes into the cloud."""
    lighting: Literal["environment", "lights"] = "environment"
    """Image-based lighting, or directional lights only (quicker without a GPU)."""

    def run(self) -> int:
        try:
            readable_recordings(self.root)
        except RecordingError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if self.results is not None and not self.results.exists():
            print(f"warning: results folder {self.results} not found: showing the recordings only", file=sys.stderr)
        try:
            server = start_server(self.host, self.port)
        except PortInUseError as e:
            print(f"error: {e.strerror}", file=sys.stderr)
            return 2
        except OSError as e:
            print(f"error: cannot serve on {self.host}:{self.port}: {e}", file=sys.stderr)
            return 2
        try:
            app = ViewerApp(server, self.root, results=self.results, recording=self.id, max_points=self.max_points,
                      stride=self.stride, lighting=self.lighting)
        except RecordingError as e:
            server.stop()
            print(f"error: {e}", file=sys.stderr)
            return 2
        if self.host not in ("127.0.0.1", "localhost", "::1"):
            print(f"warning: serving on {self.host}: anyone who can reach this machine can see the recordings",
                  file=sys.stderr)
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else f"[{self.host}]" if ":" in self.host else self.host
        print(f"fillmass viewer: http://{host}:{server.get_port()}  (Ctrl-C to stop)")
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            app.close()
            server.stop()
        return 0
