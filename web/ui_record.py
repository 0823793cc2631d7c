"""The Record tab of one browser tab: handles wired to the shared RecordSession; no logic of its own.

Every callback goes through `guard`, which turns a refusal (NotAllowed, a bad name, a bad value) into a
notification for that tab; `refresh` redraws from one `Status` snapshot, so a reconnected tab shows the truth.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from web.record import NotAllowed, RecordSession, Status

if TYPE_CHECKING:
    from web.live import LiveFeed

CAMERAS = ("front", "wrist", "tactile")
# typed names take effect with the Setup's Apply button, not key by key: viser sends every keystroke, and each
# prefix would be applied (a recording set is a folder) or refused and rolled back under the operator's fingers
NAME_FIELDS = ("recordings", "task", "instruction", "operator")
NUDGE_M = 0.01  # one key press moves the target this far
KEYS = (
    "**Keys** &nbsp; `Space` start / stop &nbsp; `Esc` emergency stop &nbsp; `1` success &nbsp; `2` failure "
    "&nbsp; `K` keep &nbsp; `D` discard &nbsp; arrows move x/y &nbsp; `PgUp`/`PgDn` up/down &nbsp; `G` gripper "
    "(a full close crushes the sim's fragile chip: the slider grips gently) &nbsp; `T` take control"
)


def notify_errors(
    client: viser.ClientHandle, action: Callable[[], object], *, what: str = "Not done"
) -> bool:
    """Run `action`; a refusal or bad input becomes a red notification for this tab. Returns success."""
    try:
        action()
        return True
    except (NotAllowed, ValueError, OSError, RuntimeError) as e:
        client.add_notification(what, str(e), color="red", auto_close_seconds=6.0)
        return False


def contact_sheet(mcap: Path, at: float, *, size: tuple[int, int] = (160, 120)) -> np.ndarray:
    """front | wrist | tactile of a recorded episode, `at` (0..1) of the way through, side by side."""
    from dataset.curation import thumbnail

    at = float(np.clip(at, 0.0, 1.0))
    return np.concatenate(
        [thumbnail(mcap.parent, mcap.name, camera=c, at=at, size=size) for c in CAMERAS], axis=1
    )


def beep_wav(frequency_hz: float = 880.0, seconds: float = 0.18, rate: int = 16_000) -> str:
    """A short tone as a base64 WAV data URI: the cue that recording has started."""
    import base64
    import io
    import wave

    t = np.arange(int(seconds * rate)) / rate
    envelope = np.minimum(1.0, np.minimum(t, seconds - t) / 0.01)  # 10 ms fades: no clicks
    samples = (0.4 * 32767 * envelope * np.sin(2 * np.pi * frequency_hz * t)).astype("<i2")
    buffer = io.BytesIO()
    with wave.open(buffer, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(samples.tobytes())
    return "data:audio/wav;base64," + base64.b64encode(buffer.getvalue()).decode()


BEEP = beep_wav()


def set_value(handle: Any, value: Any) -> None:
    """Assign a handle's value (viser's typing makes some of these setters look read-only)."""
    handle.value = value


def _clock(seconds: float) -> str:
    return f"{int(seconds // 60):02d}:{seconds % 60:04.1f}"


@dataclass
class _Cache:
    """What this tab shows now, so a refresh sends only what changed."""

    values: dict[str, Any]

    def changed(self, key: str, value: Any) -> bool:
        if self.values.get(key) == value:
            return False
        self.values[key] = value
        return True


class RecordTab:
    def __init__(
        self, client: viser.ClientHandle, session: RecordSession, feed: LiveFeed, live: viser.GuiTabHandle
    ) -> None:
        self.client = client
        self.id = f"tab-{client.client_id}"
        self.session = session
        self.feed = feed
        self._cache = _Cache({})
        self._play_stop = threading.Event()
        gui = client.gui
        run = self._run

        self.banner = gui.add_markdown("")
        self.sound = gui.add_html("")  # an <audio autoplay> is put here when a recording starts
        self.control = gui.add_button("Take control", icon=viser.Icon.HAND_GRAB, hint="T")
        self.control.on_click(lambda _: run(lambda: self.session.claim(self.id, force=True)))
        with gui.add_folder("Episode"):
            self.start = gui.add_button("Start", color="green", icon=viser.Icon.PLAYER_RECORD, hint="Space")
            self.stop = gui.add_button("Stop", color="orange", icon=viser.Icon.PLAYER_STOP, hint="Space")
            self.resume = gui.add_button("Release emergency stop", visible=False)
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        self.start.on_click(lambda _: run(lambda: self.session.start(self.id)))
        self.stop.on_click(lambda _: run(lambda: self.session.stop(self.id)))
        self.resume.on_click(lambda _: run(lambda: self.session.resume(self.id)))

        with gui.add_folder("Review", visible=False) as self.review_folder:
            self.review_text = gui.add_markdown("")
            self.success = gui.add_button("Success", color="green", icon=viser.Icon.CHECK, hint="1")
            self.failure = gui.add_button("Failure", color="red", icon=viser.Icon.X, hint="2")
            self.notes = gui.add_text("Notes", "")
            self.keep = gui.add_button("Keep", color="blue", icon=viser.Icon.DEVICE_FLOPPY, hint="K")
            self.discard = gui.add_button("Discard", icon=viser.Icon.TRASH, hint="D")
            self.scrub = gui.add_slider("Playback (s)", 0.0, 1.0, 0.05, 0.0)
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.replay = gui.add_image(
                np.zeros((120, 480, 3), np.uint8), label="recorded front | wrist | tactile"
            )
        self.success.on_click(lambda _: run(lambda: self.session.label(self.id, True, self.notes.value)))
        self.failure.on_click(lambda _: run(lambda: self.session.label(self.id, False, self.notes.value)))
        self.notes.on_update(lambda _: run(lambda: self._label_notes()))
        self.keep.on_click(lambda _: run(lambda: self.session.keep(self.id)))
        self.discard.on_click(lambda _: run(lambda: self.session.discard(self.id)))
        self.scrub.on_update(lambda _: run(lambda: self._show_recorded(self.scrub.value)))
        self.play.on_click(lambda _: self._play())

        with (
            live
        ):  # the panel beside the scene, whatever tab is open: the stop and the rig's health stay in view
            self.estop = gui.add_button(
                "EMERGENCY STOP", color="red", icon=viser.Icon.ALERT_OCTAGON, hint="Esc (any view)"
            )
            self.live_status = gui.add_markdown("")
            self.estop.on_click(lambda _: self.session.emergency_stop(self.id))
            images = {
                name: gui.add_image(np.zeros((48, 64, 3), np.uint8), label=name, format="jpeg")
                for name in CAMERAS
            }
            self.force_plot = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)),
                (
                    viser.uplot.Series(label="s"),
                    viser.uplot.Series(label="fx", stroke="#e8590c"),
                    viser.uplot.Series(label="fy", stroke="#1971c2"),
                    viser.uplot.Series(label="fz x100", stroke="#2f9e44"),
                ),
                title="virtual force (last 10 s)",
                scales={"x": {"time": False}},  # seconds relative to now, not dates
                aspect=2.2,
            )
            self.rezero = gui.add_button(
                "Re-zero tactile (nothing touching)",
                icon=viser.Icon.REFRESH,
                hint="zeroes this live view only; the episodes carry the stored reference",
            )
            self.capture_reference = gui.add_button(
                "Capture tactile reference (nothing touching)",
                icon=viser.Icon.CAMERA,
                hint="stores the gel's no-contact frame for this recording set: every episode and the live view use it",
            )
            self.reference_text = gui.add_markdown("")
        self.rezero.on_click(lambda _: feed.force.rezero())
        self.capture_reference.on_click(lambda _: run(self._capture_reference))
        feed.attach(client, images)

        with gui.add_folder("Teleop"):
            self.gripper = gui.add_slider("Gripper (0 closed, 850 open)", 0.0, 850.0, 10.0, 850.0)
            self.keys = gui.add_markdown(KEYS)
        self.gripper.on_update(lambda _: run(lambda: self.session.set_gripper(self.id, self.gripper.value)))

        with gui.add_folder("Setup", expand_by_default=False):
            setup = session.status().setup
            self.fields: dict[str, Any] = {
                "recordings": gui.add_text("Recording set", setup.recordings),
                "task": gui.add_text("Task", setup.task),
                "instruction": gui.add_text("Instruction", setup.instruction),
                "operator": gui.add_text("Operator", setup.operator),
                "countdown_s": gui.add_number("Countdown (s)", setup.countdown_s, min=0, max=60, step=0.5),
                "reset_s": gui.add_number("Reset pause (s)", setup.reset_s, min=0, max=60, step=0.5),
                "max_seconds": gui.add_number("Max length (s)", setup.max_seconds, min=1, max=3600, step=1),
                "autopilot": gui.add_checkbox("Autopilot (sim operator)", setup.autopilot),
                "sound": gui.add_checkbox("Sound cue at start", setup.sound),
            }
            self.apply = gui.add_button(
                "Apply names",
                icon=viser.Icon.CHECK,
                hint="the recording set, task, instruction and operator take effect when applied",
            )
        for name, handle in self.fields.items():
            if name not in NAME_FIELDS:  # numbers and switches: one update per change, applied at once
                handle.on_update(lambda _, name=name, handle=handle: self._configure(name, handle))
        self.apply.on_click(lambda _: self._apply_names())

        with gui.add_folder("Devices"):
            self.devices = gui.add_markdown("")

        self._commands()
        session.claim(self.id)  # the first tab takes control; later ones watch until they take it
        self.refresh(session.status())

    # ---- wiring helpers --------------------------------------------------------------------------------------
    def _run(self, action: Callable[[], object]) -> None:
        notify_errors(self.client, action)
        self.refresh(self.session.status())

    def _commands(self) -> None:
        gui, s, me = self.client.gui, self.session, self.id

        def start_stop() -> None:
            (s.stop if s.status().state in ("countdown", "recording") else s.start)(me)

        def toggle_gripper() -> None:
            target = s.teleop.target() if s.teleop is not None else None
            # other inputs (free drive) keep their gripper target apart: the gripper stream reports it
            opening = target[2] if target is not None else getattr(s.rig.latest("gripper"), "target", 850.0)
            s.set_gripper(me, 0.0 if opening > 425 else 850.0)

        bindings: list[tuple[str, Any, Callable[[], object]]] = [
            ("Start / stop recording", "space", start_stop),
            ("Emergency stop", "escape", lambda: s.emergency_stop(me)),
            ("Label success", "1", lambda: s.label(me, True, self.notes.value)),
            ("Label failure", "2", lambda: s.label(me, False, self.notes.value)),
            ("Keep episode", "K", lambda: s.keep(me)),
            ("Discard episode", "D", lambda: s.discard(me)),
            ("Take control", "T", lambda: s.claim(me, force=True)),
            ("Gripper open / close", "G", toggle_gripper),
        ]
        for label, key, delta in (
            ("Target +x", "arrowup", (NUDGE_M, 0, 0)),
            ("Target -x", "arrowdown", (-NUDGE_M, 0, 0)),
            ("Target +y", "arrowleft", (0, NUDGE_M, 0)),
            ("Target -y", "arrowright", (0, -NUDGE_M, 0)),
            ("Target up", "pageup", (0, 0, NUDGE_M)),
            ("Target down", "pagedown", (0, 0, -NUDGE_M)),
        ):
            bindings.append((label, key, self._nudger(np.array(delta, dtype=float))))
        for label, key, action in bindings:
            gui.add_command(label, hotkey=key).on_trigger(self._trigger(action))

    def _nudger(self, delta: np.ndarray) -> Callable[[], None]:
        return lambda: self.session.nudge(self.id, delta)

    def _trigger(self, action: Callable[[], object]) -> Callable[[Any], None]:
        return lambda _: self._run(action)

    def _configure(self, name: str, handle: Any) -> None:
        value = handle.value
        if not notify_errors(self.client, lambda: self.session.configure(self.id, **{name: value})):
            set_value(handle, getattr(self.session.status().setup, name))  # show what is really in force

    def _apply_names(self) -> None:
        """Apply each name field that was edited; a refused one shows the name in force again."""
        setup = self.session.status().setup
        for name in NAME_FIELDS:
            if self.fields[name].value != getattr(setup, name):
                self._configure(name, self.fields[name])

    def _capture_reference(self) -> None:
        taken = self.session.capture_tactile_reference(self.id)
        self.feed.force.use_reference(taken[0].rgb, key=taken[0].captured_ns)
        self.client.add_notification(
            "Tactile reference stored", taken[0].describe(), color="green", auto_close_seconds=4.0
        )

    def _label_notes(self) -> None:
        status = self.session.status()
        if status.state == "review" and status.review is not None:
            self.session.label(self.id, status.review.success, self.notes.value)

    # ---- review playback ----------------------------------------------------------------------------------
    def _show_recorded(self, t_s: float) -> None:
        review = self.session.status().review
        if review is not None:
            self.replay.image = contact_sheet(review.path, t_s / max(review.duration_s, 1e-3))

    def _play(self) -> None:
        review = self.session.status().review
        if review is None:
            return
        self._play_stop.set()
        stop = self._play_stop = threading.Event()

        def run() -> None:
            t = 0.0
            while t <= review.duration_s and not stop.is_set():
                set_value(self.scrub, round(t, 2))  # its on_update draws the frame
                time.sleep(0.1)
                t += 0.1

        threading.Thread(target=run, name=f"play-{self.id}", daemon=True).start()

    # ---- redraw ---------------------------------------------------------------------------------------------
    def refresh(self, status: Status) -> None:
        """Bring the tab up to date; cheap when nothing changed (called ~10 times a second)."""
        mine = status.controller == self.id
        state = status.state
        if state == "recording":
            head = f"## ● REC {_clock(status.elapsed_s)}"
        elif state == "countdown":
            head = f"## Starting in {status.countdown_left_s:.0f} s"
        elif state == "review":
            head = "## ✓ Review the episode"
        elif state == "reset":
            head = f"## ↺ Reset the scene: {status.reset_left_s:.0f} s"
        else:
            head = "## Ready to record"
        if status.estopped:
            head = "## ⚠ EMERGENCY STOP: the arm is stopped"
        who = "You have control" if mine else f"Watching (control: {status.controller or 'nobody'})"
        frames = " · ".join(
            f"{k} {v}" for k, v in sorted(status.counts.items()) if k in ("front", "wrist", "tactile")
        )
        lines = [
            head,
            f"**{who}** · set `{status.setup.recordings}` · {status.episodes_in_set} episodes · "
            f"task `{status.setup.task}`",
        ]
        if status.episode:
            lines.append(f"`{status.episode}`")
        if frames:
            lines.append(f"frames: {frames}")
        if status.message:
            lines.append(f"_{status.message}_")
        if self._cache.changed("banner", "\n\n".join(lines)):
            self.banner.content = self._cache.values["banner"]
        if self._cache.changed("buttons", (mine, state, status.estopped)):
            self.control.visible = not mine
            self.start.disabled = not (mine and state == "idle" and not status.estopped)
            self.stop.disabled = not (mine and state in ("countdown", "recording"))
            self.resume.visible = status.estopped
            self.resume.disabled = not mine
            self.gripper.disabled = not mine
            for handle in (*self.fields.values(), self.apply):
                handle.disabled = not (mine and state == "idle")
            self.fields["autopilot"].visible = status.can_autopilot
            for button in (self.success, self.failure, self.keep, self.discard):
                button.disabled = not mine
            self.capture_reference.disabled = not (mine and state == "idle")
        self._refresh_review(status)
        self._refresh_reference(status)
        bad = [h.name for h in status.health if not h.ok]
        health = (
            "devices ok"
            if not bad and not status.errors
            else "**check: " + ", ".join(bad + list(status.errors)) + "**"
        )
        if status.notes:
            health += f" · {sum(len(n) for n in status.notes.values())} device note(s) in Devices"
        rec = f"● REC {_clock(status.elapsed_s)}" if state == "recording" else state
        live = f"{'**EMERGENCY STOP** · ' if status.estopped else ''}{rec} · {health}"
        if self._cache.changed("live", live):
            self.live_status.content = live
        if self._cache.changed("episode", status.episode) and status.episode and status.setup.sound:
            self.sound.content = f'<audio autoplay src="{BEEP}" data-episode="{status.episode}"></audio>'
        if state == "countdown" and status.setup.countdown_s > 0:
            self.progress.visible = True
            set_value(self.progress, 100.0 * (1 - status.countdown_left_s / status.setup.countdown_s))
        elif self._cache.changed("progress", state):
            self.progress.visible = False

    def _refresh_reference(self, status: Status) -> None:
        """The set's no-contact reference: its age and warnings; the live force view zeroes on it."""
        ref = status.tactile_reference
        if self._cache.changed("has_tactile", ref is not None):
            self.capture_reference.visible = ref is not None
        if ref is None:
            return
        stored = self.session.tactile_reference() if ref.captured_ns is not None else None
        self.feed.force.use_reference(None if stored is None else stored.rgb, key=ref.captured_ns)
        text = f"**tactile reference**: {ref.text}" + "".join(f"\n\n**⚠ {p}**" for p in ref.problems)
        if self._cache.changed("reference", text):
            self.reference_text.content = text

    def _refresh_review(self, status: Status) -> None:
        review = status.review
        self.review_folder.visible = review is not None
        if review is None:
            self._cache.values.pop("review", None)
            return
        sim = {
            None: "",
            True: " · the simulator says: **success**",
            False: " · the simulator says: **failure**",
        }
        label = {None: "unlabelled", True: "**success**", False: "**failure**"}[review.success]
        frames = ", ".join(f"{k} {v}" for k, v in sorted(review.counts.items()))
        text = (
            f"`{review.path.name}` · {review.duration_s:.1f} s · stopped: {review.stop_reason}{sim[review.sim_success]}"
            f"\n\nlabel: {label}\n\nframes: {frames}"
        )
        if review.notes:
            text += f"\n\n{review.notes}"
        first = self._cache.changed("review", review.path)
        if self._cache.changed("review_text", text):
            self.review_text.content = text
        if first:
            set_value(self.notes, review.operator_notes)
            self.scrub.max = max(0.1, round(review.duration_s, 2))
            set_value(self.scrub, 0.0)
            self._show_recorded(0.0)

    def refresh_devices(self, status: Status) -> None:
        rows = ["| stream | rate | drops | latency | |", "|---|---|---|---|---|"]
        for h in status.health:
            latency = "" if h.latency_ms is None else f"{h.latency_ms:.0f} ms"
            mark = (
                "ok"
                if h.ok
                else ("waiting" if h.age_s is None else "**silent**" if h.age_s > 1 else "**slow**")
            )
            rows.append(
                f"| {h.name} | {h.rate_hz:.0f}/{h.nominal_hz:.0f} Hz | {h.dropped} | {latency} | {mark} |"
            )
        sent = self.feed.rates(self.client.client_id)
        if sent:
            rows.append("")
            rows.append("this tab receives: " + ", ".join(f"{k} {v:.0f} fps" for k, v in sent.items()))
        for role, error in status.errors.items():
            rows.append(f"\n**{role}**: {error}")
        for role, notes in status.notes.items():
            rows += [f"\n**{role}** (note): {note}" for note in notes]
        if self.feed.force.error:
            rows.append(f"\n**tactile**: {self.feed.force.error}")
        if status.tactile_reference is not None:
            rows.append(f"\nlive force zeroed on {self.feed.force.source}")
        text = "\n".join(rows)
        if self._cache.changed("devices", text):
            self.devices.content = text

    def refresh_force(self) -> None:
        history = list(self.feed.force.history)
        if len(history) < 2:
            return
        data = np.asarray(history, dtype=np.float64)
        t = data[:, 0] - data[-1, 0]
        self.force_plot.data = (t, data[:, 1], data[:, 2], data[:, 3] * 100.0)

    def close(self) -> None:
        self._play_stop.set()
        self.feed.detach(self.client.client_id)
        self.session.release(self.id)
