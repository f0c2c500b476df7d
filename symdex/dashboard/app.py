"""The dashboard: a viser server (through Newton's ViewerViser) showing a ``RolloutSource``.

ViewerViser draws the model's shapes for all worlds and provides Pause / Step / Reset (play is
unticking Pause). On top of it: a timeline over every frame since the reset (seek, step back,
speed; the keys space, arrows, Home and End; a click on any chart seeks there, and every chart
marks the step on show and where episodes ended), the mirror-error forensics (a per-step log plot,
the worst joint and body, the bodies over a threshold coloured by how far over, a jump to the first
step over it), camera presets framed for the 3-D view beside the docked control panel, the seed and
action controls, the per-subtask plots, saving the rollout to a file and exporting its frames as
PNGs. What takes long (a first step that compiles Warp's kernels, a seek far ahead, an export) is
shown at the top of the panel and on the page, with Cancel where it can stop.

Browser callbacks run on viser's threads; everything that touches the source (a simulation) runs
on the thread that calls ``run``, through ViewerViser's event handling and this class's command
queue.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import io
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser
import warp as wp
from newton.viewer import ViewerViser
from PIL import Image, ImageDraw, ImageFont, PngImagePlugin

from symdex.dashboard.frames import Frame, LiveRollout, RecordedRollout, RolloutSource, world_labels
from symdex.dashboard.layout import WorldLayout, add_markers, layout_worlds
from symdex.dashboard.page import Page, PageStatus, SlowCalls, element_id
from symdex.dashboard.plots import PALETTE, VIEWS, PlotGroup, SeriesPlot
from symdex.dashboard.recording import save_recording
from symdex.dashboard.timeline import MEASURES, Timeline
from symdex.dashboard.training import RunWatcher, ScalarBoard, port_moved

IDLE_S = 1.0 / 15.0  # redraw period while paused, so display options still apply
FRAME_S = 1.0 / 30.0  # at most this many redraws a second while playing
STEP_BUDGET_S = 0.25  # simulation time per loop when running ahead, so the page stays responsive
CHART_S = 0.25  # the error plot and the subtask plots are sent at most this often while playing
SEARCH_LIMIT = 2000  # steps a live search for a threshold crossing simulates before it gives up
SLOW_SEEK_S = 1.0  # a seek or search simulating ahead shows on the page, with Cancel, once it has run this long
ERROR_FLOOR = 1e-9  # the error plot's floor: an exact zero has no logarithm
SPEEDS = {"0.1×": 0.1, "0.25×": 0.25, "0.5×": 0.5, "1×": 1.0, "2×": 2.0, "4×": 4.0,
          "as fast as possible": math.inf}
CAMERAS = ("front", "top", "behind")
# The robots' bases are at -x, their hands reach towards +x: the front view looks back at the palms
# and the object between them, the view from behind has the forearms in the way.
CAMERA_DIRECTIONS = {"front": (1.0, 0.0, 0.6), "top": (0.08, 0.0, 1.0), "behind": (-1.0, 0.25, 0.55)}
PANEL_WIDTH = 420  # px: the control panel, docked at the page's right edge so that it covers none of the 3-D view
# The 3-D view a camera preset is framed for until a browser reports its own: what is left of a
# 1280x800 window beside the panel (a wider window shows more around the same picture).
NOMINAL_VIEW = (1280 - PANEL_WIDTH, 800)
NEWTON_OPTIONS_UNUSED = ("show_contacts", "show_contact_normals", "show_contact_disks", "show_contact_forces",
                         "show_particles", "show_springs", "show_triangles", "picking_enabled")
"""ViewerViser's display toggles that show nothing here: contacts are not logged to the viewer,
there are no particles, springs or cloth, and picking is disabled (dragging a body would break the
symmetry on show)."""
# A body over the threshold takes a colour by how far over (no subtask's: those are the arms' tints
# below it): yellow just over, orange at 10x, red at 100x, dark purple from 1000x.
ERROR_STOPS = np.array([[255, 230, 0], [255, 140, 0], [215, 25, 28], [90, 0, 60]]) / 255.0
SHARED_TARGET = (235, 235, 235)  # a target no one subtask owns (box-lift's box goal): no subtask's colour either
TARGET_RADIUS = 0.012  # m: visible next to a palm, small enough not to hide the fingers


def _fmt(value: float) -> str:
    return f"{value:.2e}"


def error_colours(errors: np.ndarray, threshold: float) -> np.ndarray:
    """RGB in [0, 1] for mirror errors over ``threshold``, along ERROR_STOPS, a decade apart."""
    decades = np.log10(np.maximum(errors, threshold) / threshold)
    at = np.clip(decades, 0.0, len(ERROR_STOPS) - 1.0)
    low = np.minimum(at.astype(int), len(ERROR_STOPS) - 2)
    share = (at - low)[..., None]
    return ERROR_STOPS[low] * (1.0 - share) + ERROR_STOPS[low + 1] * share


def error_legend(threshold: float) -> str:
    """The colour map's key: a bar from the threshold to 1000 times it."""
    stops = ", ".join("#{:02x}{:02x}{:02x}".format(*(np.round(c * 255).astype(int))) for c in ERROR_STOPS)
    labels = "".join(f"<span>{threshold * 10.0 ** k:.0e}{'+' if k == len(ERROR_STOPS) - 1 else ''}</span>"
                     for k in range(len(ERROR_STOPS)))
    return (f'<div style="font-size: 0.8em; margin: 0.2em 0 0.4em">'
            f'<div style="height: 0.8em; border-radius: 2px; background: linear-gradient(to right, {stops})"></div>'
            f'<div style="display: flex; justify-content: space-between">{labels}</div>'
            "<div>a body's mirror error, where over the threshold; below it an arm keeps its subtask's tint</div>"
            "</div>")


def parse_threshold(text: str) -> float:
    """A threshold typed as ``1e-4``, ``0.0001`` or ``2.5e-3``; ValueError with what to write instead."""
    try:
        value = float(text.strip())
    except ValueError:
        raise ValueError(f"{text.strip()!r} is not a number: write one as 1e-4 or 0.0001") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{text.strip()!r}: a threshold is a positive number, as 1e-4")
    return value


def frame_camera(points: np.ndarray, direction, fov: float, aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a camera looking at ``points`` (n, 3) from ``direction``, as near as it
    can be with every point inside its view (vertical field of view ``fov`` rad, width / height
    ``aspect``), with a margin of a tenth."""
    forward = -np.asarray(direction, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    look_at = (points.min(axis=0) + points.max(axis=0)) / 2.0
    relative = points - look_at
    half_height = np.tan(fov / 2.0) / 1.1
    half_width = half_height * aspect
    depth = relative @ forward
    distance = max(float(np.max(np.abs(relative @ right) / half_width - depth)),
                   float(np.max(np.abs(relative @ up) / half_height - depth)), 0.1)
    return look_at - distance * forward, look_at


def stamp(image: np.ndarray, text: str) -> Image.Image:
    """The rendered frame with ``text`` (its step and sim time) in its top-left corner."""
    picture = Image.fromarray(image).convert("RGB")
    draw = ImageDraw.Draw(picture)
    font = ImageFont.load_default(size=max(14, picture.height // 36))
    left, top, right, bottom = draw.textbbox((10, 8), text, font=font)
    draw.rectangle((left - 6, top - 4, right + 6, bottom + 4), fill=(20, 20, 20))
    draw.text((10, 8), text, fill=(255, 255, 255), font=font)
    return picture


class _Command:
    """Work queued from a browser callback for the loop's thread."""

    def __init__(self, name: str, value: object = None) -> None:
        self.name, self.value = name, value


@dataclass
class _Export:
    """Frames being rendered by ``client``'s browser into ``folder``, one at a time."""

    client: viser.ClientHandle
    folder: Path
    frames: list[Frame]
    shown: int  # the step on show before the export, shown again after it
    width: int
    height: int
    started: float = field(default_factory=time.perf_counter)
    done: int = 0
    pending: concurrent.futures.Future | None = None


class Dashboard:
    """Serve ``source`` on ``host:port`` (port 0: a free one); call ``run`` (or ``start``) to animate it.
    Recordings and exported frames are written in ``output_dir`` only, whatever a page asks for.

    ``source`` may be a function that builds it: the page is served first (``announce`` gets the
    lines to print: the URL, and where the port moved) and says what the build is doing meanwhile."""

    def __init__(self, source: RolloutSource | Callable[[], RolloutSource], *, host: str = "127.0.0.1",
                 port: int = 8080, seed: int = 0, output_dir: str | Path = "dashboard", verbose: bool = False,
                 announce: Callable[[str], None] | None = None) -> None:
        self.output_dir = Path(output_dir)
        # viser prints its URLs in a box whatever ``verbose`` says; ``announce`` gets the one to open.
        with contextlib.redirect_stdout(io.StringIO()) if not verbose else contextlib.nullcontext():
            self.viewer = ViewerViser(host=host, port=port, paused=True, verbose=verbose, label="SYMDEX dashboard")
        self.server: viser.ViserServer = self.viewer.server
        self.requested_port = port
        self.url = f"http://{self.server.get_host()}:{self.server.get_port()}"
        self.server.gui.main_panel.dock_right()
        self.server.gui.main_panel.set_width(PANEL_WIDTH)
        self.status = PageStatus(self.server)
        wp.init()  # which resolves the kernel cache's folder
        self._slow = SlowCalls(self.status, wp.config.kernel_cache_dir)
        if announce is not None:
            moved = port_moved(port, self.server)
            for line in ([moved] if moved else []) + [f"SYMDEX dashboard: {self.url}"]:
                announce(line)
        if callable(source):
            try:
                with self._slow.watching("building the rollout"):
                    source = source()
            except BaseException:
                self._slow.close()
                self.viewer.close()
                raise
        self.source = source
        name = source.info.name or source.info.scene
        self.page = Page(self.server, f"SYMDEX · {'replay of ' if isinstance(source, RecordedRollout) else ''}{name}")
        self.viewer.picking_enabled = False
        for option in NEWTON_OPTIONS_UNUSED:
            # ViewerViser keeps its toggles private; hiding them is all that is asked of them.
            handle = self.viewer._viewer_option_handles.get(option)
            if handle is not None:
                handle.visible = False
        self.viewer.set_model(source.model)
        self._state = source.model.state()
        self._base_colours = source.model.shape_color.numpy().copy()
        self._shape_body = source.model.shape_body.numpy()
        self._shown_colours = self._base_colours.copy()
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seed = seed
        self._timeline = Timeline()
        self._labels = world_labels(source.info.r3.group.order)
        self._run_ahead: tuple[Callable[[Frame], bool], int, str] | None = None  # stop when true, step limit, why
        self._run_ahead_started = 0.0
        self._export: _Export | None = None
        self._renders = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="symdex-render")
        self._threshold = 1e-3
        self._due = 0.0  # steps owed to the playing speed
        self._shown_at: deque[tuple[float, int]] = deque(maxlen=120)  # (time, step) of the recent frames shown
        self._drawn_at: deque[float] = deque(maxlen=120)
        self._status_sent = 0.0
        self._charts_sent = 0.0
        self._charts_with_cursor: list[str] = []
        self._watcher: RunWatcher | None = None
        self._follow: int | None = None  # the world the camera follows
        self._followed: np.ndarray | None = None

        with self._slow.watching("starting the rollout"):
            first = source.reset(seed)
        self.layout = layout_worlds(source.info.r3, first.body_q[0, :, :3].astype(np.float64))
        self.viewer.world_offsets = wp.array(self.layout.offsets, dtype=wp.vec3, device=source.model.device)
        self.labels, self.plane = add_markers(self.server.scene, source.info.r3, self.layout)
        self.targets = self._add_targets(first)
        self._build_gui()
        self.viewer.set_reset_callback(lambda: self._reset(self._seed))
        self._set_camera("front")
        self._restart(source.frames if isinstance(source, RecordedRollout) else [first])

    def _add_targets(self, frame: Frame) -> list[list[viser.IcosphereHandle]]:
        """A sphere per target point and world, in the colour of the subtask that owns the point (the
        arm holding it is tinted alike); ``[world][point]``."""
        info = self.source.info
        handles = []
        for world, label in enumerate(self._labels):
            row = []
            for point, name in enumerate(info.targets):
                owner = next((k for k, subtask in enumerate(info.subtasks) if subtask in name.split("/")), None)
                colour = SHARED_TARGET if owner is None else tuple(
                    int(PALETTE[owner % len(PALETTE)][i:i + 2], 16) for i in (1, 3, 5))
                position = (frame.targets[world, point] if frame.targets is not None else np.zeros(3))
                row.append(self.server.scene.add_icosphere(
                    f"/targets/{label}/{name}", radius=TARGET_RADIUS, color=colour, subdivisions=2,
                    position=position + self.layout.offsets[world], cast_shadow=False, receive_shadow=False))
            handles.append(row)
        return handles

    # --- camera ---------------------------------------------------------------------------------
    def _framed_points(self, world: int | None) -> np.ndarray:
        """The corners of the box the worlds (or one world) are drawn in, with their arms' reach."""
        layout: WorldLayout = self.layout
        centres = layout.centres if world is None else layout.centres[world:world + 1]
        low = centres.min(axis=0) - [layout.radius, layout.radius, 0.0]
        high = centres.max(axis=0) + [layout.radius, layout.radius, 0.0]
        low[2], high[2] = layout.z_range
        return np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])

    def _set_camera(self, preset: str) -> None:
        """``CAMERAS`` look at all worlds; ``follow <world>`` at one world, from the front, moving with
        it. Each browser's view is framed for its own 3-D view's shape, new browsers' for NOMINAL_VIEW."""
        self._follow = None
        world = None
        if preset.startswith("follow "):
            world = self._follow = self._labels.index(preset.removeprefix("follow "))
            self._followed = self._world_centre(world)
        points = self._framed_points(world)
        direction = CAMERA_DIRECTIONS.get(preset, CAMERA_DIRECTIONS["front"])
        fov = self.server.initial_camera.fov
        position, look_at = frame_camera(points, direction, fov, NOMINAL_VIEW[0] / NOMINAL_VIEW[1])
        # ViewerViser keeps the camera new browsers get; its public set_camera takes no target point.
        self.viewer._set_camera_request(position, look_at, np.array([0.0, 0.0, 1.0]))
        for client in self.server.get_clients().values():
            camera = client.camera
            if camera.image_width > 0 and camera.image_height > 0:
                position, look_at = frame_camera(points, direction, camera.fov,
                                                 camera.image_width / camera.image_height)
                with client.atomic():
                    camera.look_at, camera.position = look_at, position

    def _world_centre(self, world: int) -> np.ndarray:
        """Where world ``world``'s bodies are drawn, on average, in the frame on show."""
        positions = self._timeline.frame.body_q[world, :, :3].astype(np.float64)
        return positions.mean(axis=0) + self.layout.offsets[world]

    def _follow_world(self) -> None:
        if self._follow is None or self._followed is None:
            return
        centre = self._world_centre(self._follow)
        shift = centre - self._followed
        if np.linalg.norm(shift) < 0.01:
            return
        self._followed = centre
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.look_at = np.asarray(client.camera.look_at) + shift
                client.camera.position = np.asarray(client.camera.position) + shift

    # --- GUI ------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui, source = self.server.gui, self.source
        put = self._commands.put

        with gui.add_folder("Timeline", order=0.5):
            self.timeline_slider = gui.add_slider("Timeline", min=0, max=1, step=1, initial_value=0)
            self.transport = gui.add_button_group("Go", ("|◀", "◀", "▶", "▶|"))
            self.goto = gui.add_number("Go to step", initial_value=0, min=0, step=1,
                                       hint="Seek (a click on a chart seeks too); on a live rollout a step not "
                                            "simulated yet is simulated to")
            self.speed = gui.add_dropdown("Speed", tuple(SPEEDS), initial_value="1×")
            self.playback = gui.add_markdown("")
            gui.add_markdown("Keys: space plays and pauses, ← → step, Home and End go to the first and last step")
        self.timeline_slider.on_update(lambda e: e.client_id is not None and put(_Command("seek", int(e.target.value))))
        self.goto.on_update(lambda e: e.client_id is not None and put(_Command("seek", int(e.target.value))))
        self.transport.on_click(lambda e: put(_Command("transport", str(e.target.value))))
        keys = {}
        for label, hotkey, key, command in (("Play or pause", "space", " ", _Command("play")),
                                            ("Step back", "arrowleft", "ArrowLeft", _Command("transport", "◀")),
                                            ("Step forward", "arrowright", "ArrowRight", _Command("transport", "▶")),
                                            ("First step", "home", "Home", _Command("transport", "|◀")),
                                            ("Last step", "end", "End", _Command("transport", "▶|"))):
            handle = gui.add_command(label, hotkey=hotkey)
            handle.on_trigger(lambda _, command=command: put(command))
            keys[key] = element_id(handle)
        # The arrows also turn viser's camera: the page's script takes them first.
        self.page.update(seek=element_id(self.goto), keys={key: keys[key] for key in ("ArrowLeft", "ArrowRight")})

        with gui.add_folder("Mirror error", order=0.8) as errors:
            self.readout = gui.add_markdown("")
            self.threshold = gui.add_text("Threshold", initial_value="1e-3",
                                          hint="A number as 1e-4 or 0.0001: in m for bodies, rad for joints")
            self.measure = gui.add_dropdown("Measure", tuple(MEASURES), initial_value="bodies [m]")
            self.first_above = gui.add_button("First step above threshold")
            self.worst_step = gui.add_button("Worst step")
            self.colour_diverging = gui.add_checkbox("Colour diverging bodies", initial_value=True,
                                                     hint="Bodies whose mirror error is over the threshold, "
                                                          "by how far over")
            self.legend = gui.add_html(error_legend(self._threshold))
            self.forensics = gui.add_markdown("")
        self.first_above.on_click(lambda _: put(_Command("first_above")))
        self.worst_step.on_click(lambda _: put(_Command("worst")))
        self.threshold.on_update(lambda e: put(_Command("threshold", str(e.target.value))))
        self.measure.on_update(lambda _: put(_Command("charts")))
        # log10 of the errors on a linear axis: uPlot's own log axis labels 1e-5 as "0" (viser can pass
        # it no tick formatter), and the errors span 1e-7 (round-off) to 1e-1.
        self.error_plot = SeriesPlot(gui, "mirror error, log10", ("joints [rad]", "bodies [m]", "threshold"),
                                     "step", history=self._timeline.capacity)
        self._error_folder = errors

        with gui.add_folder("View", order=0.9, expand_by_default=False):
            camera = gui.add_button_group("Camera", CAMERAS)
            follow = gui.add_button_group("Follow", self._labels)
            show_plane = gui.add_checkbox("Mirror plane", initial_value=True, disabled=self.plane is None)
            show_labels = gui.add_checkbox("World labels", initial_value=True)
            show_targets = gui.add_checkbox("Task targets", initial_value=bool(source.info.targets),
                                            disabled=not source.info.targets,
                                            hint="Spheres where the task wants things: " +
                                                 (", ".join(source.info.targets) or "this source has none"))
            self.colour_subtasks = gui.add_checkbox("Colour arms by subtask", initial_value=bool(source.info.subtasks),
                                                    disabled=not source.info.subtasks)
        camera.on_click(lambda e: put(_Command("camera", str(e.target.value))))
        follow.on_click(lambda e: put(_Command("camera", f"follow {e.target.value}")))
        show_plane.on_update(lambda e: self.plane is not None and setattr(self.plane, "visible", e.target.value))
        show_labels.on_update(lambda e: [setattr(label, "visible", e.target.value) for label in self.labels])
        show_targets.on_update(lambda e: [setattr(h, "visible", e.target.value) for row in self.targets for h in row])

        with gui.add_folder("Symmetric rollout", order=1.0):
            gui.add_markdown(source.info.title)
            if isinstance(source, LiveRollout):
                seed = gui.add_number("Seed", initial_value=self._seed, min=0, step=1)
                actions = gui.add_dropdown("Actions", source.action_modes, initial_value=source.action_mode,
                                           hint="scripted: the task's scripted solution, planned for each world "
                                                "from its start")
                seed.on_update(lambda event: put(_Command("seed", int(event.target.value))))
                actions.on_update(lambda event: put(_Command("actions", str(event.target.value))))
                self._action_mode = source.action_mode
            else:
                self._action_mode = getattr(source, "action_mode", "")
            self.driver = gui.add_markdown("")
            self.driver_status = gui.add_markdown("")
            where = f"in {self.output_dir.resolve()} (the dashboard's --output-dir)"
            self.recording_file = gui.add_text("Recording file", initial_value="rollout.npz", hint=f"A .npz {where}")
            save = gui.add_button("Save recording")
            save.on_click(lambda _: put(_Command("save", self.recording_file.value)))
            self.export_folder = gui.add_text("Export folder", initial_value="rollout_frames", hint=f"A folder {where}")
            export = gui.add_button("Export frames (PNG)",
                                    hint="Every step of the timeline as this browser's view draws it, one PNG a step "
                                         "with its step in a corner; ffmpeg -i frame_%05d.png rollout.mp4 makes a "
                                         "video of them")
            export.on_click(lambda event: event.client is not None and put(
                _Command("export", (event.client, self.export_folder.value))))
            self.recording_status = gui.add_markdown("")
        with gui.add_folder("Subtasks", order=2.0) as folder:
            self.assignment = gui.add_markdown("")
            self.episode_end = gui.add_markdown("")
            chart_view = gui.add_dropdown("Chart values", VIEWS, initial_value=VIEWS[0],
                                          hint="The success bonus can dwarf the shaping terms: clip its spikes or "
                                               "read the values on a log scale")
        chart_view.on_update(lambda e: put(_Command("chart_view", str(e.target.value))))
        self.plots = PlotGroup(gui, folder, x_label="step", history=self._timeline.capacity)
        self._show_driver()

    def _show_driver(self, frame: Frame | None = None) -> None:
        """The action mode and the checkpoint that acted at ``frame`` (which may change during a
        rollout that follows a training run), else the source's."""
        policy = (frame.policy if frame is not None else "") or self.source.info.policy
        content = (f"**actions** {self._action_mode or 'recorded'}"
                   + (f" · **checkpoint** `{policy}`" if policy else ""))
        if self.driver.content != content:
            self.driver.content = content
        status = getattr(self.source, "driver_status", "")
        if self.driver_status.content != status:
            self.driver_status.content = status

    def _apply_commands(self) -> None:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return
            name, value = command.name, command.value
            if self._export is not None and name not in ("camera", "chart_view", "threshold", "charts"):
                # The frame on show is the one being rendered: what would change it waits for the export.
                self.recording_status.content = "exporting frames: cancel the export (top of the panel) first"
                continue
            if name == "seed":
                self._seed = int(value)
                self._reset(self._seed)
            elif name == "actions":
                self.source.set_action_mode(str(value))
                self._action_mode = str(value)
                self._show_driver()
                self._reset(self._seed)
            elif name == "save":
                self._save(str(value))
            elif name == "export":
                self._start_export(*value)
            elif name == "seek":
                self._seek(int(value))
            elif name == "transport":
                self._transport(str(value))
            elif name == "play":
                # ViewerViser has no public pause setter; its own Pause checkbox writes this field.
                self.viewer._paused = not self.viewer.is_paused()
            elif name == "first_above":
                self._find_first_above()
            elif name == "worst":
                self._show(self._timeline.worst(MEASURES[self.measure.value]).step)
            elif name == "camera":
                self._set_camera(str(value))
            elif name == "threshold":
                self._set_threshold(str(value))
            elif name == "chart_view":
                self.plots.set_view(str(value))
                self._push_charts(force=True)
            elif name == "charts":
                self._push_charts(force=True)
                self._show(self._timeline.frame.step)

    def _set_threshold(self, text: str) -> None:
        try:
            self._threshold = parse_threshold(text)
        except ValueError as error:
            self.forensics.content = f"threshold {error}; still {self._threshold:.0e}"
            return
        self.legend.content = error_legend(self._threshold)
        self._push_charts(force=True)
        self._show(self._timeline.frame.step)

    def _save(self, name: str) -> None:
        frames = self._timeline.frames
        try:
            path = inside(self.output_dir, name)
            path.parent.mkdir(parents=True, exist_ok=True)
            written = save_recording(path, self.source.info, frames, self._action_mode)
        except (OSError, ValueError) as error:
            self.recording_status.content = f"not saved: {error}"
            return
        self.recording_status.content = (f"saved {len(frames)} frames of "
                                         f"{self.source.model.world_count} worlds to `{written.resolve()}`")

    # --- exporting frames -----------------------------------------------------------------------
    def _start_export(self, client: viser.ClientHandle, folder: str) -> None:
        """Render each stored step in ``client``'s browser from its camera, one PNG a step, while the
        loop runs on (``_continue_export``): the page stays live and the export can be cancelled."""
        try:
            path = inside(self.output_dir, folder)
            path.mkdir(parents=True, exist_ok=True)
        except (OSError, ValueError) as error:
            self.recording_status.content = f"export stopped: {error}"
            return
        self._run_ahead = None
        self.viewer._paused = True  # the frame on show is the one rendered
        self._export = _Export(client, path, list(self._timeline.frames), self._timeline.frame.step,
                               client.camera.image_width, client.camera.image_height)
        self.status.show("Exporting frames", f"0 of {len(self._export.frames)}", cancellable=True)

    def _continue_export(self) -> None:
        job = self._export
        if self.status.cancelled.is_set():
            self._finish_export(f"export cancelled after {job.done} of {len(job.frames)} frames, in `{job.folder}`")
            return
        if job.pending is None:
            frame = job.frames[job.done]
            self._show(frame.step)
            self._draw()  # sent before the render request, which the browser answers after drawing it
            job.pending = self._renders.submit(job.client.get_render, height=job.height, width=job.width,
                                               timeout=60.0)
            return
        if not job.pending.done():
            return
        try:
            image = job.pending.result()
            frame = job.frames[job.done]
            info = PngImagePlugin.PngInfo()
            info.add_text("step", str(frame.step))
            stamp(image, f"step {frame.step} · {frame.step * self.source.info.dt:.2f} s").save(
                job.folder / f"frame_{frame.step:05d}.png", pnginfo=info)
        except (OSError, TimeoutError, RuntimeError) as error:
            self._finish_export(f"export stopped: {error}")
            return
        job.done, job.pending = job.done + 1, None
        if job.done == len(job.frames):
            self._finish_export(f"exported {job.done} frames to `{job.folder.resolve()}`")
            return
        per_frame = (time.perf_counter() - job.started) / job.done
        self.status.show("Exporting frames", f"{job.done} of {len(job.frames)} ({per_frame:.1f} s a frame, "
                                             f"about {per_frame * (len(job.frames) - job.done):.0f} s left)",
                         cancellable=True)

    def _finish_export(self, message: str) -> None:
        shown, self._export = self._export.shown, None
        self.status.clear()
        self.recording_status.content = message
        self._show(shown)

    # --- the timeline ---------------------------------------------------------------------------
    def _reset(self, seed: int) -> None:
        if self._export is not None:
            self.recording_status.content = "exporting frames: cancel the export (top of the panel) first"
            return
        self._end_run_ahead()
        if isinstance(self.source, RecordedRollout):
            frames = self.source.frames
        else:
            with self._slow.watching("starting the rollout"):
                frames = [self.source.reset(seed)]
        self._restart(frames)

    def _restart(self, frames: list[Frame]) -> None:
        self._timeline.restart(frames)
        self.plots.clear()
        for frame in self._timeline.frames:
            self.plots.add(frame.step, frame.curves)
        self._push_charts(force=True)
        self._show(self._timeline.first_step)

    def _advance(self) -> None:
        """One step forward: through the stored frames, then by simulating (a recording: from its start)."""
        timeline = self._timeline
        if not timeline.at_newest:
            timeline.index += 1
        elif isinstance(self.source, RecordedRollout):
            timeline.index = 0  # a recording plays on from its start
        else:
            with self._slow.watching(f"simulating step {timeline.last_step + 1}"):
                frame = self.source.step()
            if frame.step <= timeline.last_step:  # the source started over by itself
                self._restart([frame])
                return
            timeline.append(frame)
            self.plots.add(frame.step, frame.curves)

    def _seek(self, step: int) -> None:
        timeline = self._timeline
        if step > timeline.last_step and not isinstance(self.source, RecordedRollout):
            self._begin_run_ahead(lambda frame: frame.step >= step, step - timeline.last_step,
                                  f"simulating to step {step}")
            return
        self._show(step)

    def _transport(self, button: str) -> None:
        timeline = self._timeline
        if button == "|◀":
            self._show(timeline.first_step)
        elif button == "◀":
            self._show(timeline.frame.step - 1)
        elif button == "▶":
            self._advance()
            self._push_charts(force=True)
            self._show(timeline.frame.step)
        elif button == "▶|":
            self._show(timeline.last_step)

    def _find_first_above(self) -> None:
        threshold, measure = self._threshold, MEASURES[self.measure.value]
        found = self._timeline.first_above(threshold, measure)
        if found is not None:
            self._show(found.step)
        elif isinstance(self.source, RecordedRollout):
            self.forensics.content = f"no step of the recording has a {self.measure.value} error above {threshold:.2e}"
        else:
            self._begin_run_ahead(lambda frame: getattr(frame.mirror, measure) > threshold, SEARCH_LIMIT,
                                  f"searching for a {self.measure.value} error above {threshold:.2e}")

    def _begin_run_ahead(self, stop: Callable[[Frame], bool], limit: int, why: str) -> None:
        self._timeline.index = len(self._timeline) - 1
        self._run_ahead = (stop, limit, why)
        self._run_ahead_started = time.perf_counter()

    def _end_run_ahead(self) -> None:
        if self._run_ahead is not None:
            self._run_ahead = None
            self.status.clear()

    def _continue_run_ahead(self) -> None:
        """Simulate towards the pending seek or search for a while, then show where it got."""
        stop, left, why = self._run_ahead
        if self.status.cancelled.is_set():
            self._end_run_ahead()
            self._push_charts(force=True)
            self.forensics.content = f"stopped {why} at step {self._timeline.last_step}: cancelled"
            self._show(self._timeline.frame.step)
            return
        started = time.perf_counter()
        while left > 0 and time.perf_counter() - started < STEP_BUDGET_S:
            self._advance()
            left -= 1
            if stop(self._timeline.frame):
                self._end_run_ahead()
                self._push_charts(force=True)
                self._show(self._timeline.frame.step)
                return
        if left == 0:
            self._end_run_ahead()
            self._push_charts(force=True)
            self.forensics.content = f"stopped {why} after {SEARCH_LIMIT} steps: not found"
        else:
            self._run_ahead = (stop, left, why)
            if time.perf_counter() - self._run_ahead_started > SLOW_SEEK_S:
                self.status.show(why[:1].upper() + why[1:], f"at step {self._timeline.last_step} after "
                                 f"{time.perf_counter() - self._run_ahead_started:.0f} s", cancellable=True)
            self._push_charts()
        self._show(self._timeline.frame.step)

    # --- showing a frame ------------------------------------------------------------------------
    def _show(self, step: int) -> None:
        frame = self._timeline.seek(step)
        self._shown_at.append((time.perf_counter(), frame.step))
        self._state.body_q.assign(frame.body_q.reshape(-1, 7))
        self._colour_bodies(frame)
        timeline = self._timeline
        with self.server.atomic():
            self.timeline_slider.max = max(timeline.last_step, timeline.first_step + 1)
            self.timeline_slider.min = timeline.first_step
            self.timeline_slider.value = frame.step
            self.goto.value = frame.step
            self.readout.content = self._readout(frame)
            self.playback.content = self._playback(frame)
            if self.assignment.content != frame.assignment:
                self.assignment.content = frame.assignment
            ended = next((f for f in reversed(timeline.frames[: timeline.index + 1]) if f.ended), None)
            self.episode_end.content = (f"**last episode end** step {ended.step}: {ended.ended}"
                                        if ended is not None else "")
            self._show_driver(frame)
            if frame.targets is not None:
                for world, row in enumerate(self.targets):
                    for point, handle in enumerate(row):
                        handle.position = frame.targets[world, point] + self.layout.offsets[world]
            self.page.update(step=frame.step, steps=(timeline.first_step, timeline.last_step),
                             episodes=timeline.episode_ends)
        self._follow_world()

    def _readout(self, frame: Frame) -> str:
        worst_joints = self._timeline.worst("joints")
        worst_bodies = self._timeline.worst("bodies")
        mirror = frame.mirror
        return (f"**step** {frame.step} · **episode** {frame.episode}\n\n"
                "| mirror error | now | worst on the timeline |\n|---|---|---|\n"
                f"| joints [rad] | {_fmt(mirror.joints)} | {_fmt(worst_joints.mirror.joints)} at step "
                f"{worst_joints.step} |\n"
                f"| bodies [m] | {_fmt(mirror.bodies)} | {_fmt(worst_bodies.mirror.bodies)} at step "
                f"{worst_bodies.step} |\n\n"
                f"worst now: joint {mirror.worst_joint or '-'}, body {mirror.worst_body or '-'}")

    def _playback(self, frame: Frame) -> str:
        """Sim time, and over the last two seconds the simulated seconds per second and the redraws."""
        now = time.perf_counter()
        recent = [(t, s) for t, s in self._shown_at if now - t < 2.0]
        rtf = 0.0
        if len(recent) > 1:
            rtf = max(0.0, (recent[-1][1] - recent[0][1]) * self.source.info.dt / (now - recent[0][0]))
        fps = sum(now - t < 2.0 for t in self._drawn_at) / 2.0
        self._status_sent = now
        timeline = self._timeline
        where = "newest" if timeline.at_newest else f"of {timeline.last_step}"
        return (f"**sim time** {frame.step * self.source.info.dt:.2f} s · step {frame.step} ({where}) · "
                f"**real-time factor** {rtf:.2f} · **{fps:.0f} FPS**")

    def _colour_bodies(self, frame: Frame) -> None:
        """Arms in their subtask's colour; bodies whose mirror error is over the threshold by how far over."""
        colours = self._base_colours.copy()
        shape_body = self._shape_body
        bodies = frame.body_q.shape[1]
        moving = shape_body >= 0
        world, local = np.where(moving, shape_body // bodies, 0), np.where(moving, shape_body % bodies, 0)
        if self.colour_subtasks.value and frame.holders is not None:
            robot_of = np.full(bodies, -1)
            for robot, robot_bodies in enumerate(self.source.info.robot_bodies):
                robot_of[list(robot_bodies)] = robot
            for subtask in range(frame.holders.shape[1]):
                tint = np.array([int(PALETTE[subtask][i:i + 2], 16) / 255.0 for i in (1, 3, 5)])
                holder = frame.holders[world, subtask]
                mask = moving & (robot_of[local] == holder) & (robot_of[local] >= 0)
                colours[mask] = 0.35 * colours[mask] + 0.65 * tint
        if self.colour_diverging.value:
            errors = frame.mirror.body_errors[world, local].astype(np.float64)
            mask = moving & (errors > self._threshold)
            colours[mask] = error_colours(errors[mask], self._threshold)
        if not np.array_equal(colours, self._shown_colours):
            self._shown_colours = colours
            self.source.model.shape_color.assign(colours.astype(np.float32))

    def _push_charts(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._charts_sent < CHART_S:
            return
        self._charts_sent = now
        timeline = self._timeline
        steps = np.array([f.step for f in timeline.frames], dtype=np.float64)
        threshold = max(self._threshold, ERROR_FLOOR)
        rows = np.maximum(np.stack([timeline.errors("joints"), timeline.errors("bodies"),
                                    np.full(len(steps), threshold)], axis=1), ERROR_FLOOR)
        self.error_plot.replace(steps, np.log10(rows))
        measure = MEASURES[self.measure.value]
        first = timeline.first_above(threshold, measure)
        with self.server.atomic():
            with self._error_folder:
                self.error_plot.push()
            if self._run_ahead is None:
                self.forensics.content = (
                    f"first step above {threshold:.2e} ({self.measure.value}): **{first.step}**, at "
                    f"{first.mirror.worst_body if measure == 'bodies' else first.mirror.worst_joint}"
                    if first is not None else f"no stored step is above {threshold:.2e} ({self.measure.value})")
            self.plots.push()
        charts = [element_id(plot.handle) for plot in (self.error_plot, *self.plots.plots.values())
                  if plot.handle is not None]
        if charts != self._charts_with_cursor:
            self._charts_with_cursor = charts
            self.page.update(cursor=charts)

    def _draw(self) -> None:
        self.viewer.begin_frame(self._timeline.frame.step * self.source.info.dt)
        self.viewer.log_state(self._state)
        self.viewer.end_frame()
        self._drawn_at.append(time.perf_counter())

    # --- loop -----------------------------------------------------------------------------------
    def run(self) -> None:
        """Play (at the chosen speed, simulating where the timeline ends), redraw, until ``close``."""
        last = time.perf_counter()
        while not self._stop.is_set():
            started = time.perf_counter()
            self._apply_commands()
            playing = not self.viewer.is_paused()
            step = self.viewer.should_step()  # also applies Pause / Step / Reset from the browser
            if self._export is not None:
                self._continue_export()
            elif self._run_ahead is not None:
                self._continue_run_ahead()
            elif step:
                self._play(started - last if playing else None)
            else:
                self._due = 0.0
            last = started
            if self._export is None:
                self._draw()
            if self._run_ahead is None and started - self._status_sent > 0.5:
                self.playback.content = self._playback(self._timeline.frame)
            period = FRAME_S if step or self._run_ahead is not None or self._export is not None else IDLE_S
            self._stop.wait(max(0.0, period - (time.perf_counter() - started)))

    def _play(self, elapsed: float | None) -> None:
        """Advance one step (a Step press, ``elapsed`` None) or as many as ``elapsed`` seconds of play owe."""
        speed = SPEEDS[self.speed.value]
        if elapsed is None:
            count = 1
        elif math.isinf(speed):
            count = SEARCH_LIMIT
        else:
            self._due = min(self._due + elapsed * speed / self.source.info.dt, 10.0 * speed / FRAME_S + 1.0)
            count = int(self._due)
            self._due -= count
        started = time.perf_counter()
        for _ in range(count):
            self._advance()
            if time.perf_counter() - started > STEP_BUDGET_S:
                self._due = 0.0  # slower than asked: play on from here instead of catching up
                break
        self._push_charts(force=elapsed is None)
        self._show(self._timeline.frame.step)

    def watch_runs(self, runs: list[str]) -> None:
        """Add the logged scalars of training runs (directories), re-read while they train, in a panel
        of their own at the page's left edge (minimised: open it to compare the curves)."""
        panel = self.server.gui.add_panel()
        with panel.add_tab("Training runs"):
            board = ScalarBoard(self.server.gui, order=0.0, title="Training runs", page=self.page)
        panel.dock_left()
        panel.set_width(640)
        panel.minimize()
        self._watcher = RunWatcher(board, runs)
        self._watcher.start()

    def start(self) -> None:
        """Run in a background thread (for tests and notebooks)."""
        self._thread = threading.Thread(target=self.run, name="symdex-dashboard", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._watcher is not None:
            self._watcher.close()
        self._slow.close()
        self._renders.shutdown(wait=False, cancel_futures=True)
        self.viewer.close()

    @property
    def frame(self) -> Frame:
        """The frame on show."""
        return self._timeline.frame

    @property
    def timeline(self) -> Timeline:
        return self._timeline

    @property
    def threshold_value(self) -> float:
        """The mirror-error threshold in force (the last valid one typed)."""
        return self._threshold


def inside(folder: Path, name: str) -> Path:
    """``name`` (relative to ``folder``, or absolute) as a path in ``folder``. Raises ValueError for
    one that leads out of it, by ``..``, an absolute path or a link: any client of the page types
    these names, and the server writes with its user's rights."""
    if not name.strip():
        raise ValueError("no name given")
    path = folder / name
    if not path.resolve().is_relative_to(folder.resolve()):
        raise ValueError(f"{name} is outside {folder.resolve()}; the dashboard writes there only (--output-dir)")
    return path


def serve_forever(dashboard: Dashboard) -> None:
    """Run until Ctrl-C."""
    try:
        dashboard.run()
    except KeyboardInterrupt:
        pass
    finally:
        dashboard.close()
