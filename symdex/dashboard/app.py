"""The dashboard: a viser server (through Newton's ViewerViser) showing a ``RolloutSource``.

ViewerViser draws the model's shapes for all worlds and provides the Pause / Step / Reset controls
(play is unticking Pause). On top of it: the seed and action controls, the live mirror-error
readout, the per-subtask plots, and saving the rollout to a file. Browser callbacks run on viser's
threads; everything that touches the source (a simulation) runs on the thread that calls ``run``,
through ViewerViser's event handling and this class's command queue.
"""

from __future__ import annotations

import contextlib
import io
import queue
import threading
import time

import numpy as np
import viser
import warp as wp
from newton.viewer import ViewerViser

from symdex.dashboard.layout import add_markers, layout_worlds
from symdex.dashboard.plots import PlotGroup
from symdex.dashboard.recording import Recorder, save_recording
from symdex.dashboard.rollout import Frame, LiveRollout, RolloutSource

IDLE_S = 1.0 / 15.0  # redraw period while paused, so display options still apply
CAMERA_PITCH_DEG, CAMERA_YAW_DEG = -30.0, 15.0


def _readout(frame: Frame, worst: tuple[float, float]) -> str:
    return (f"**step** {frame.step} · **episode** {frame.episode}\n\n"
            "| mirror error | now | max since reset |\n|---|---|---|\n"
            f"| joints [rad] | {frame.mirror.joints:.2e} | {worst[0]:.2e} |\n"
            f"| bodies [m] | {frame.mirror.bodies:.2e} | {worst[1]:.2e} |")


class Dashboard:
    """Serve ``source`` on ``host:port`` (port 0: a free one); call ``run`` (or ``start``) to animate it."""

    def __init__(self, source: RolloutSource, *, host: str = "127.0.0.1", port: int = 8080, seed: int = 0,
                 recording_path: str = "rollout.npz", verbose: bool = False) -> None:
        self.source = source
        # viser prints its URLs in a box whatever ``verbose`` says; serve_forever prints the one to open.
        with contextlib.redirect_stdout(io.StringIO()) if not verbose else contextlib.nullcontext():
            self.viewer = ViewerViser(host=host, port=port, paused=True, verbose=verbose, label="SYMDEX dashboard")
        self.server: viser.ViserServer = self.viewer.server
        self.url = f"http://{self.server.get_host()}:{self.server.get_port()}"
        self.viewer.picking_enabled = False  # dragging a body would break the symmetry on show
        self.viewer.set_model(source.model)
        self._state = source.model.state()
        self._commands: queue.SimpleQueue[tuple[str, object]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._recorder = Recorder()
        self._seed = seed

        first = source.reset(seed)
        layout = layout_worlds(source.info.r3, first.body_q[0, :, :3].astype(np.float64))
        self.viewer.world_offsets = wp.array(layout.offsets, dtype=wp.vec3, device=source.model.device)
        add_markers(self.server.scene, source.info.r3, layout)
        self._aim_camera(layout.centres, layout.radius)
        self._build_gui(recording_path)
        self.viewer.set_reset_callback(lambda: self._reset(self._seed))
        self._show(first)

    def _aim_camera(self, centres: np.ndarray, radius: float) -> None:
        """From behind the robots (-x), a little to the side so a mirror plane shows as a sheet."""
        pitch, yaw = np.deg2rad(CAMERA_PITCH_DEG), np.deg2rad(CAMERA_YAW_DEG)
        front = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
        span = float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)))
        position = centres.mean(axis=0) - front * (1.6 * span + 4.0 * radius)
        self.viewer.set_camera(wp.vec3(*position), pitch=CAMERA_PITCH_DEG, yaw=CAMERA_YAW_DEG)

    # --- GUI ------------------------------------------------------------------------------------
    def _build_gui(self, recording_path: str) -> None:
        gui, source = self.server.gui, self.source
        gui.configure_theme(control_width="large")  # room for the readout table and the plots
        with gui.add_folder("Symmetric rollout", order=1.0):
            gui.add_markdown(source.info.title)
            if isinstance(source, LiveRollout):
                seed = gui.add_number("Seed", initial_value=self._seed, min=0, step=1)
                actions = gui.add_dropdown("Actions", source.action_modes, initial_value=source.action_modes[0])
                seed.on_update(lambda event: self._commands.put(("seed", int(event.target.value))))
                actions.on_update(lambda event: self._commands.put(("actions", str(event.target.value))))
            self.readout = gui.add_markdown("")
            self.recording_file = gui.add_text("Recording file", initial_value=recording_path)
            save = gui.add_button("Save recording")
            save.on_click(lambda _: self._commands.put(("save", self.recording_file.value)))
            self.recording_status = gui.add_markdown("")
        with gui.add_folder("Subtasks", order=2.0) as folder:
            self.assignment = gui.add_markdown("")
        self.plots = PlotGroup(gui, folder, x_label="step")

    def _apply_commands(self) -> None:
        while True:
            try:
                command, value = self._commands.get_nowait()
            except queue.Empty:
                return
            if command == "seed":
                self._seed = int(value)
                self._reset(self._seed)
            elif command == "actions":
                self.source.set_action_mode(str(value))
                self._reset(self._seed)
            elif command == "save":
                self._save(str(value))

    def _save(self, path: str) -> None:
        try:
            written = save_recording(path, self.source.info, list(self._recorder.frames))
        except (OSError, ValueError) as error:
            self.recording_status.content = f"not saved: {error}"
            return
        self.recording_status.content = (f"saved {len(self._recorder.frames)} frames of "
                                         f"{self.source.model.world_count} worlds to `{written.resolve()}`")

    # --- frames ---------------------------------------------------------------------------------
    def _reset(self, seed: int) -> None:
        self._show(self.source.reset(seed))

    def _show(self, frame: Frame) -> None:
        self._frame = frame
        if frame.step == 0:  # a reset, or a replay starting over
            self._recorder.restart()
            self.plots.clear()
            self._worst = (0.0, 0.0)
        self._worst = (max(self._worst[0], frame.mirror.joints), max(self._worst[1], frame.mirror.bodies))
        self._state.body_q.assign(frame.body_q.reshape(-1, 7))
        self._recorder.append(frame)
        with self.server.atomic():
            self.readout.content = _readout(frame, self._worst)
            if self.assignment.content != frame.assignment:
                self.assignment.content = frame.assignment
            self.plots.add(frame.step, frame.curves)
            self.plots.push()

    def _draw(self) -> None:
        self.viewer.begin_frame(self._frame.step * self.source.info.dt)
        self.viewer.log_state(self._state)
        self.viewer.end_frame()

    # --- loop -----------------------------------------------------------------------------------
    def run(self) -> None:
        """Step while playing (at most in real time), redraw, until ``close``."""
        while not self._stop.is_set():
            started = time.perf_counter()
            self._apply_commands()
            stepped = self.viewer.should_step()  # also applies Pause / Step / Reset from the browser
            if stepped:
                self._show(self.source.step())
            self._draw()
            period = self.source.info.dt if stepped else IDLE_S
            self._stop.wait(max(0.0, period - (time.perf_counter() - started)))

    def start(self) -> None:
        """Run in a background thread (for tests and notebooks)."""
        self._thread = threading.Thread(target=self.run, name="symdex-dashboard", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.viewer.close()

    @property
    def frame(self) -> Frame:
        """The frame on show."""
        return self._frame


def serve_forever(dashboard: Dashboard) -> None:
    """Run until Ctrl-C."""
    print(f"SYMDEX dashboard: {dashboard.url}", flush=True)
    try:
        dashboard.run()
    except KeyboardInterrupt:
        pass
    finally:
        dashboard.close()

