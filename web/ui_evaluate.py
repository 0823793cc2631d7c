"""The Evaluate tab of one browser tab: handles wired to the shared `Evaluation`; no logic of its own.

Load a policy (a stage-II checkpoint served by the app, or a policy server's URL), set the protocol, run trials
(pause, take over, stop), review them with the sim's verdict, and watch the results table grow. The camera and
tactile views and the emergency stop are in the Live panel beside every tab.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import viser

from web.evaluate import EvalStatus, Evaluation, Scores, TrialStatus
from web.record import Status
from web.ui_record import notify_errors, set_value

NONE = "(none)"
NO_CHECKPOINT = "no stage-II checkpoint yet: train one in the Train tab"


def _figures(trial: TrialStatus) -> str:
    """The policy's speed in one line: chunk latency (median), the control rate achieved, the share held."""
    latency = "-" if trial.latency_ms is None else f"{trial.latency_ms:.0f} ms"
    rate = "-" if trial.control_hz is None else f"{trial.control_hz:.1f} Hz"
    held = "-" if trial.held_share is None else f"{trial.held_share:.0%}"
    return f"latency median **{latency}** · control **{rate}** · arm held **{held}** of ticks"


class EvaluateTab:
    def __init__(self, client: viser.ClientHandle, evaluation: Evaluation) -> None:
        self.client = client
        self.id = f"tab-{client.client_id}"
        self.evaluation = evaluation
        self._shown: dict[str, Any] = {}
        self._scores = Scores(0, "", None)
        gui = client.gui
        run = self._run

        self.banner = gui.add_markdown("")
        with gui.add_folder("Trial"):
            self.counter = gui.add_markdown("")
            self.start = gui.add_button("Start trial", color="green", icon=viser.Icon.PLAYER_PLAY)
            self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.resume = gui.add_button("Resume", icon=viser.Icon.PLAYER_PLAY, visible=False)
            self.take_over = gui.add_button(
                "Take over",
                icon=viser.Icon.HAND_GRAB,
                hint="you drive (gizmo, keys) for the rest of the trial",
            )
            self.stop = gui.add_button("Stop trial", color="orange", icon=viser.Icon.PLAYER_STOP)
            self.progress = gui.add_progress_bar(0.0, visible=False)
            self.trial_text = gui.add_markdown("")
        self.start.on_click(lambda _: run(lambda: self.evaluation.start_trial(self.id)))
        self.pause.on_click(lambda _: run(lambda: self.evaluation.pause(self.id)))
        self.resume.on_click(lambda _: run(lambda: self.evaluation.resume(self.id)))
        self.take_over.on_click(lambda _: run(lambda: self.evaluation.take_over(self.id)))
        self.stop.on_click(lambda _: run(lambda: self.evaluation.stop_trial(self.id)))

        session = evaluation.session
        with gui.add_folder("Review the trial", visible=False) as self.review_folder:
            self.review_text = gui.add_markdown("")
            self.success = gui.add_button("Success", color="green", icon=viser.Icon.CHECK)
            self.failure = gui.add_button("Failure", color="red", icon=viser.Icon.X)
            self.notes = gui.add_text("Notes", "")
            self.keep = gui.add_button("Keep", color="blue", icon=viser.Icon.DEVICE_FLOPPY)
            self.discard = gui.add_button(
                "Discard", icon=viser.Icon.TRASH, hint="redo this trial on its scene"
            )
        self.success.on_click(lambda _: run(lambda: session.label(self.id, True, self.notes.value)))
        self.failure.on_click(lambda _: run(lambda: session.label(self.id, False, self.notes.value)))
        self.notes.on_update(lambda _: run(self._label_notes))
        self.keep.on_click(lambda _: run(lambda: session.keep(self.id)))
        self.discard.on_click(lambda _: run(lambda: session.discard(self.id)))

        with gui.add_folder("Results"):
            self.table = gui.add_markdown("")
            self.files = gui.add_markdown("")
            self.figures = gui.add_markdown("")

        with gui.add_folder("Policy"):
            self.checkpoint = gui.add_dropdown("Checkpoint", (NONE,))
            self.no_checkpoint = gui.add_markdown(f"_{NO_CHECKPOINT}_")
            self.url = gui.add_text(
                "or server URL", "", hint="ws://HOST:PORT of `vtam serve-policy` (e.g. on a GPU box)"
            )
            self.token = gui.add_text(
                "Server token",
                "",
                hint="the access token of a server off this machine (`vtam serve-policy --token`); "
                "default $VTAM_POLICY_TOKEN",
            )
            self.device = gui.add_text(
                "Device", "cpu", hint="where the app's own policy server runs a checkpoint: cpu, cuda, cuda:1"
            )
            self.load = gui.add_button("Load", color="blue", icon=viser.Icon.PLUG_CONNECTED)
            self.unload = gui.add_button("Unload", icon=viser.Icon.PLUG_CONNECTED_X)
            self.policy_text = gui.add_markdown("")
        self.load.on_click(lambda _: run(self._load))
        self.unload.on_click(lambda _: run(lambda: self.evaluation.unload(self.id)))

        with gui.add_folder("Protocol"):
            protocol = evaluation.status().protocol
            self.fields: dict[str, Any] = {
                "trials": gui.add_number("Trials per task", protocol.trials, min=1, max=1000, step=1),
                "label": gui.add_text("Label (ablation)", protocol.label, hint="e.g. no-tactile"),
                "seconds": gui.add_number("Time limit (s)", protocol.seconds, min=1, max=600, step=1),
            }
        for name, handle in self.fields.items():
            handle.on_update(lambda _, name=name, handle=handle: self._configure(name, handle))

        self.refresh_slow()
        self.refresh(session.status())

    # ---- wiring helpers --------------------------------------------------------------------------------------
    def _run(self, action: Callable[[], object]) -> None:
        notify_errors(self.client, action)
        self.refresh(self.evaluation.session.status(), force=True)

    def _load(self) -> None:
        checkpoint = str(self.checkpoint.value)
        url = str(self.url.value).strip()
        if not url and checkpoint == NONE:
            raise ValueError(f"{NO_CHECKPOINT}, or enter a policy server URL")
        self.evaluation.load(
            self.id,
            checkpoint="" if url else checkpoint,
            url=url,
            token=str(self.token.value),
            device=str(self.device.value),
        )

    def _configure(self, name: str, handle: Any) -> None:
        value = handle.value
        if name == "trials":
            value = int(value)
        if not notify_errors(self.client, lambda: self.evaluation.configure(self.id, **{name: value})):
            set_value(handle, getattr(self.evaluation.status().protocol, name))  # show what is in force
        self.refresh_slow()

    def _label_notes(self) -> None:
        status = self.evaluation.session.status()
        if status.state == "review" and status.review is not None:
            self.evaluation.session.label(self.id, status.review.success, self.notes.value)

    def _changed(self, key: str, value: Any) -> bool:
        if self._shown.get(key) == value:
            return False
        self._shown[key] = value
        return True

    # ---- redraw ---------------------------------------------------------------------------------------------
    def refresh_slow(self) -> None:
        """The checkpoint list and the results table: they read the disk (the app's loop, once a second)."""
        names = tuple(self.evaluation.checkpoints())
        if self._changed("checkpoints", names):
            options = names or (NONE,)
            keep = self.checkpoint.value
            self.checkpoint.options = options
            set_value(self.checkpoint, keep if keep in options else options[0])
            self.no_checkpoint.visible = not names
        self._scores = scores = self.evaluation.scores()
        table = scores.table or "_no trials yet_"
        if self._changed("table", table):
            self.table.content = table
        root = self.evaluation.session.data.root
        folder = self.evaluation.folder.relative_to(root)
        files = (
            f"tables in the data folder: `{folder}/results.md` · `{folder}/results.csv`"
            if scores.tables is not None
            else f"_results.md and results.csv are written to `{folder}/` after each kept trial_"
        )
        if self._changed("files", files):
            self.files.content = files

    def refresh(self, status: Status, *, force: bool = False) -> None:
        """Bring the tab up to date from one session snapshot; cheap when nothing changed (~10 times a second)."""
        if force:
            self._shown.pop("buttons", None)
        ev = self.evaluation.status(status)
        mine = status.controller == self.id
        trial = status.trial
        state = status.state
        running = state == "recording" and trial is not None
        self._banner(status, ev, mine)
        policy = {"none": "", "loading": "⏳ ", "loaded": "✓ ", "failed": "⚠ "}[ev.policy] + ev.text
        if self._changed("policy", policy):
            self.policy_text.content = policy
        counter = self._counter(status, ev)
        if self._changed("counter", counter):
            self.counter.content = counter
        paused = running and trial is not None and trial.paused
        taken = running and trial is not None and trial.taken_over
        complete = ev.checkpoint is not None and self._scores.done >= ev.protocol.trials
        buttons = (mine, state, status.estopped, ev.policy, running, paused, taken, complete)
        if self._changed("buttons", buttons):
            idle = state == "idle"
            self.load.disabled = not (mine and state != "recording" and ev.policy != "loading")
            self.unload.disabled = not (mine and state != "recording" and ev.policy != "none")
            for handle in (self.checkpoint, self.url, self.token, self.device):
                handle.disabled = not (mine and state != "recording")
            for handle in self.fields.values():
                handle.disabled = not (mine and state != "recording")
            ready = mine and idle and not status.estopped and ev.policy == "loaded" and not complete
            self.start.disabled = not ready
            self.pause.visible = not paused
            self.resume.visible = paused
            self.pause.disabled = not (mine and running and not taken)
            self.resume.disabled = not (mine and running and not taken)
            self.take_over.disabled = not (mine and running and not taken)
            self.stop.disabled = not (mine and running)
            for button in (self.success, self.failure, self.keep, self.discard):
                button.disabled = not mine
        if running and trial is not None:
            self.progress.visible = True
            set_value(self.progress, min(100.0, 100.0 * trial.driving_s / trial.seconds))
        elif self._changed("progress", state):
            self.progress.visible = False
        shown = trial or ev.last
        text = self._trial_text(shown, running) if shown is not None else ""
        if self._changed("trial_text", text):
            self.trial_text.content = text
        figures = f"**last trial's policy**: {ev.last.figures}" if ev.last is not None else ""
        if self._changed("figures", figures):
            self.figures.content = figures
        self._refresh_review(status)

    def _banner(self, status: Status, ev: EvalStatus, mine: bool) -> None:
        trial, state = status.trial, status.state
        if status.estopped:
            head = "## ⚠ EMERGENCY STOP: the arm is stopped"
        elif state == "recording" and trial is not None:
            who = (
                "you drive"
                if trial.taken_over
                else "paused: the arm holds"
                if trial.paused
                else "the policy drives"
            )
            head = f"## ● Trial {trial.number + 1} · {trial.driving_s:.1f} s · {who}"
        elif state == "recording":
            head = "## A demonstration is recording (Record tab)"
        elif state == "review" and trial is not None:
            head = "## ✓ Review the trial"
        elif ev.policy == "loaded":
            head = "## Ready: start a trial"
        elif ev.policy == "loading":
            head = "## Loading the policy ..."
        else:
            head = "## Load a policy to evaluate"
        who = "You have control" if mine else f"Watching (control: {status.controller or 'nobody'})"
        lines = [head, f"**{who}** · task `{status.setup.task}` · trials go to `recordings/eval`"]
        if status.message:
            lines.append(f"_{status.message}_")
        text = "\n\n".join(lines)
        if self._changed("banner", text):
            self.banner.content = text

    def _counter(self, status: Status, ev: EvalStatus) -> str:
        protocol, trial = ev.protocol, status.trial
        if trial is not None:
            name = protocol.scored_as(trial.checkpoint)
            return f"**trial {trial.number + 1} of {protocol.trials}** · {name} · seed {trial.seed}"
        if ev.checkpoint is None:
            return f"{protocol.trials} trials per task; load a policy to count its trials"
        done = self._scores.done
        name = protocol.scored_as(ev.checkpoint)
        if done >= protocol.trials:
            return f"**{done} of {protocol.trials} trials done** · {name}: the protocol is complete"
        return f"**trial {done + 1} of {protocol.trials}** next · {name} · {done} done"

    def _trial_text(self, trial: TrialStatus, running: bool) -> str:
        verdict = (
            f" · sim: **{trial.verdict}**" if trial.verdict and "the sim says" not in trial.ended else ""
        )
        if running:
            head = f"{trial.driving_s:.1f} / {trial.seconds:g} s{verdict}"
        else:
            mark = "⚠ " if trial.failed else ""
            head = f"trial {trial.number + 1} ended: {mark}**{trial.ended}**{verdict}"
            if trial.failed:
                head += "\n\n_release the emergency stop in the Live panel; check the policy (Unload, Load)_"
        return f"{head}\n\n{_figures(trial)}"

    def _refresh_review(self, status: Status) -> None:
        review, trial = status.review, status.trial
        visible = review is not None and trial is not None
        if self._changed("review_visible", visible):
            self.review_folder.visible = visible
        if review is None or trial is None:
            self._shown.pop("review", None)
            return
        sim = (
            f"the simulator says: **{review.verdict or 'not placed in time'}**"
            if review.sim_success is not None
            else "no simulator here: you judge it"
        )
        label = {None: "unlabelled", True: "**success**", False: "**failure**"}[review.success]
        text = (
            f"`{review.path.name}` · {review.duration_s:.1f} s · stopped: {review.stop_reason}\n\n{sim}"
            f"\n\nlabel: {label}"
        )
        if trial.taken_over:
            text += "\n\n**you took over**: the verdict includes your driving; label it as the protocol says"
        if review.notes:
            text += "\n\n" + review.notes.replace("\n", "\n\n")
        if self._changed("review_text", text):
            self.review_text.content = text
        if self._changed("review", review.path):
            set_value(self.notes, review.operator_notes)
