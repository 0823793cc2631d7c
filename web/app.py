"""`vtam app`: the Viser app. It builds one set of handles per browser tab and wires them to session objects
(recording, curation, training, evaluation) that hold all the logic and outlive every tab.

    vtam app --port 8080 --data DATA     # http://127.0.0.1:8080

Safety of the server (Viser has no authentication and no Origin check): it binds to 127.0.0.1 unless told
otherwise, the public share tunnel is switched off, and every callback checks the session's state itself.
web/access.py refuses websockets from other origins and, with a token (required beyond loopback), shows a new
tab only a token form until the right token is entered: no view, no scene, no control before that.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from collect.config import RigConfig
from collect.devices import ArmState, GripperState
from collect.recorder.recorder import RecorderSettings
from collect.session import wait_until_live
from web.access import Access, is_loopback
from web.curate import Curation
from web.evaluate import Evaluation
from web.live import LiveFeed
from web.paths import DataRoot
from web.record import NotAllowed, RecordSession, Setup, app_rig
from web.scene import ArmScene
from web.train import TrainJobs
from web.ui_curate import CurateTab
from web.ui_evaluate import EvaluateTab
from web.ui_record import RecordTab
from web.ui_train import TrainTab

REFRESH_HZ = 10.0


@dataclass
class AppOptions:
    data: Path
    host: str = "127.0.0.1"
    port: int = 8080
    rig: RigConfig | None = None  # None: the simulated rig
    meshes: Path | None = None  # a folder of UFACTORY's xArm6 meshes to draw the arm with
    settings: RecorderSettings | None = None
    setup: Setup = field(default_factory=Setup)
    token: str | None = None  # every tab must enter it first; required when `host` is not loopback

    def __post_init__(self) -> None:
        if not is_loopback(self.host) and self.token is None:
            raise ValueError(f"serving on {self.host} needs an access token: set AppOptions.token")


@dataclass(frozen=True)
class Page:
    """The handles of one browser tab."""

    record: RecordTab
    curate: CurateTab
    train: TrainTab
    evaluate: EvaluateTab


class App:
    def __init__(self, options: AppOptions) -> None:
        self.options = options
        self.data = DataRoot(options.data).ensure()
        self._stack = contextlib.ExitStack()
        self._tabs: dict[int, Page] = {}
        self._tabs_lock = threading.Lock()
        self._stop = threading.Event()
        self._last_drag = 0.0
        self.started_s = 0.0
        self.access = Access(options.token, loopback=is_loopback(options.host))

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def __enter__(self) -> App:
        t0 = time.perf_counter()
        try:
            rig = self.options.rig or app_rig()
            self.session = self._stack.enter_context(
                RecordSession(self.data, rig, settings=self.options.settings, setup=self.options.setup)
            )
            wait_until_live(self.session.rig)
            self.curation = self._stack.enter_context(Curation(self.data))
            threading.Thread(target=self.curation.warm_up, name="curate-warm-up", daemon=True).start()
            self.jobs = TrainJobs(self.data)
            self.evaluation = Evaluation(self.session, self.jobs)
            self._stack.callback(self.evaluation.close)  # before the rig closes: the policy's server ends
            with self.access.guarding():  # raises, after the server started, when the checks are not in place
                self.server = viser.ViserServer(
                    host=self.options.host, port=self.options.port, label="vtam-studio", verbose=False
                )
                self._stack.callback(self.server.stop)
            _disable_share_tunnel(self.server)
            self.server.gui.configure_theme(
                control_width="large",
                show_share_button=False,
                brand_color=(25, 113, 194),
            )
            self.server.scene.set_up_direction("+z")
            self.server.initial_camera.position = (1.25, -0.85, 0.75)
            self.server.initial_camera.look_at = (0.35, 0.0, 0.1)
            self.feed = LiveFeed(self.server, self.session.latest, ["front", "wrist", "tactile"]).start()
            self._stack.callback(self.feed.close)
            self.scene = self._build_scene()
            self.server.on_client_connect(self._connect)
            self.server.on_client_disconnect(self._disconnect)
            for target in (self._loop, self._slow_loop):
                loop = threading.Thread(target=target, name=f"app{target.__name__}", daemon=True)
                loop.start()
                self._stack.callback(loop.join, timeout=2.0)
            self._stack.callback(self._stop.set)
        except BaseException:
            self._stack.close()
            raise
        self.started_s = time.perf_counter() - t0
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    @property
    def url(self) -> str:
        return f"http://{self.options.host}:{self.server.get_port()}"

    # ---- tabs ------------------------------------------------------------------------------------------------
    def _connect(self, client: viser.ClientHandle) -> None:
        if self.access.is_open(client.client_id):
            self._build_page(client)
        else:
            self._ask_token(client)

    def _ask_token(self, client: viser.ClientHandle) -> None:
        """The only thing an unauthenticated tab gets: the token field and its button (web/access.py lets
        nothing else it sends through).

        Viser hands a client's GUI input only to that client's own handles (`client.gui` registers on the
        client's connection), so one tab cannot press another's buttons; what any client can reach is the
        server-scoped scene, i.e. the gizmo, hence the check in `_dragged`."""
        intro = client.gui.add_markdown("**vtam-studio**: enter the access token the app was started with.")
        token = client.gui.add_text("Access token", initial_value="")
        enter = client.gui.add_button("Enter")
        self.access.admit_inputs(client.client_id, {token._impl.uuid, enter._impl.uuid})

        @enter.on_click
        async def _(_: viser.GuiEvent) -> None:
            outcome = await self.access.try_token(client.client_id, token.value)
            if outcome == "wrong":
                client.add_notification(
                    "Wrong access token", "Try again.", color="red", auto_close_seconds=4.0
                )
            elif outcome == "opened":
                for handle in (intro, token, enter):
                    handle.remove()
                await asyncio.get_running_loop().run_in_executor(None, self._build_page, client)

    def _build_page(self, client: viser.ClientHandle) -> None:
        panel = client.gui.add_panel()
        live = panel.add_tab("Live", viser.Icon.VIDEO)
        panel.dock_left()
        panel.set_width(420)
        tabs = client.gui.add_tab_group()
        with tabs.add_tab("Record", viser.Icon.PLAYER_RECORD):
            record = RecordTab(client, self.session, self.feed, live)
        with tabs.add_tab("Curate", viser.Icon.LIST_DETAILS):
            curate = CurateTab(client, self.curation)
        with tabs.add_tab("Train", viser.Icon.CHART_LINE):
            train = TrainTab(client, self.jobs, self.data)
        with tabs.add_tab("Evaluate", viser.Icon.TARGET):
            evaluate = EvaluateTab(client, self.evaluation)
        with self._tabs_lock:
            self._tabs[client.client_id] = Page(record, curate, train, evaluate)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._tabs_lock:
            tab = self._tabs.pop(client.client_id, None)
        if tab is not None:
            tab.record.close()

    def tabs(self) -> list[Page]:
        with self._tabs_lock:
            return list(self._tabs.values())

    # ---- the scene -------------------------------------------------------------------------------------------
    def _build_scene(self) -> ArmScene:
        scene = ArmScene(self.server, meshes=self.options.meshes)
        scene.on_target(self._dragged)
        thread = threading.Thread(target=self._scene_loop, args=(scene,), name="app-scene", daemon=True)
        thread.start()
        self._stack.callback(thread.join, timeout=2.0)
        return scene

    def _dragged(self, position: np.ndarray, rotation: np.ndarray, client_id: int | None) -> None:
        if not self.access.is_open(client_id):
            return  # web/access.py drops such drags already; this keeps the rule where the target is set
        self._last_drag = time.monotonic()
        try:
            self.session.set_target(f"tab-{client_id}", position, rotation)
        except NotAllowed as e:
            client = self.server.get_clients().get(client_id) if client_id is not None else None
            if client is not None:
                client.add_notification("Not done", str(e), color="red", auto_close_seconds=4.0)
            self._last_drag = 0.0  # the scene loop puts the gizmo back on the real target

    def _scene_loop(self, scene: ArmScene) -> None:
        """Pose the arm from the measured joints at the cameras' rate; keep the gizmo on the target when the
        operator is not dragging it (the autopilot drives, or a new episode sent the arm home)."""
        while not self._stop.wait(1.0 / 30.0):
            try:
                arm, grip = self.session.rig.latest("arm"), self.session.rig.latest("gripper")
                if isinstance(arm, ArmState):
                    scene.update(arm.joints, grip.position if isinstance(grip, GripperState) else 850.0)
                world = self.session.objects()
                if world is not None:
                    scene.update_objects(
                        world.chip_pose,
                        world.chip_size,
                        world.plate_position,
                        world.plate_radius,
                        crushed=world.chip_crushed,
                    )
                target = self.session.teleop.target() if self.session.teleop is not None else None
                idle = time.monotonic() - self._last_drag > 0.5
                if target is not None and idle and float(np.linalg.norm(scene.target[0] - target[0])) > 1e-3:
                    scene.set_target(target[0], target[1])
            except Exception as e:  # the scene is a view: it never takes the app down
                print(f"[app] scene update failed: {e!r}")
                self._stop.wait(1.0)

    # ---- the refresh loop ------------------------------------------------------------------------------------
    def _loop(self) -> None:
        """The Record and Evaluate views at 10 Hz: timers, banners, device status, the force plot, the trial.
        Nothing slow here."""
        period = 1.0 / REFRESH_HZ
        k = 0
        while not self._stop.wait(period):
            k += 1
            try:
                self.session.tick()
                status = self.session.status()
                for page in self.tabs():
                    page.record.refresh(status)
                    if k % 5 == 0:
                        page.record.refresh_devices(status)
                    if k % 2 == 0:
                        page.record.refresh_force()
                    page.evaluate.refresh(status)
            except Exception as e:  # the loop keeps the page alive; the error goes to the log
                print(f"[app] refresh failed: {e!r}")

    def _slow_loop(self) -> None:
        """Curate and Train read the disk (listings, thumbnails, metrics): once a second, on their own thread,
        so a slow disk or a busy worker never freezes the Record view."""
        while not self._stop.wait(1.0):
            for page in self.tabs():
                for refresh in (page.curate.refresh, page.train.refresh, page.evaluate.refresh_slow):
                    try:
                        refresh()
                    except Exception as e:
                        print(f"[app] {refresh.__qualname__} failed: {e!r}")


def _disable_share_tunnel(server: viser.ViserServer) -> None:
    """Any client may ask Viser for a public share URL, button or not: refuse the request outright."""
    from viser import _messages

    websock = server._websock_server
    websock.unregister_handler(_messages.ShareUrlRequest)
    websock.unregister_handler(_messages.ShareUrlDisconnect)
    server.request_share_url = lambda verbose=True: None  # type: ignore[method-assign]
