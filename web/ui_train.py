"""The Train tab of one browser tab: handles wired to the shared `TrainJobs`; no logic of its own.

Launch stage I or II as a background process (it outlives the page and the app), follow step, ETA and the loss
curves per term from the trainer's metrics file, read the log, cancel, and list checkpoints.
"""

from __future__ import annotations

import shlex
import time

import numpy as np
import viser

from web.paths import DataRoot
from web.train import PRESETS, TrainJobs
from web.ui_record import notify_errors, set_value

NONE = "(none)"
COLOURS = ("#1971c2", "#e8590c", "#2f9e44", "#9c36b5", "#f08c00", "#0c8599")


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(seconds)
    return (
        f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
        if seconds >= 3600
        else f"{seconds // 60}m{seconds % 60:02d}s"
    )


class TrainTab:
    def __init__(self, client: viser.ClientHandle, jobs: TrainJobs, data: DataRoot) -> None:
        self.client = client
        self.jobs = jobs
        self.data = data
        self._plot: viser.GuiUplotHandle | None = None
        self._plot_terms: tuple[str, ...] = ()
        self._shown = ""
        self._listed: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())
        gui = client.gui
        with gui.add_folder("New run"):
            self.dataset = gui.add_dropdown("Dataset", (NONE,))
            self.preset = gui.add_dropdown("Preset", PRESETS, initial_value="tiny")
            self.stage = gui.add_dropdown("Stage", ("1", "2"), initial_value="1")
            self.init = gui.add_dropdown("Stage-1 run (stage 2)", (NONE,), visible=False)
            self.steps = gui.add_number("Steps", 200, min=1, max=10_000_000, step=1)
            self.name = gui.add_text("Run name", "")
            self.extra = gui.add_text("More options", "", hint="e.g. --optim.batch-size 4 --optim.lr 1e-4")
            self.launch = gui.add_button("Start training", color="green", icon=viser.Icon.PLAYER_PLAY)
        with gui.add_folder("Runs"):
            self.run = gui.add_dropdown("Run", (NONE,))
            self.summary = gui.add_markdown("")
            self.progress = gui.add_progress_bar(0.0)
            self.cancel = gui.add_button("Cancel run", color="red", icon=viser.Icon.PLAYER_STOP)
            self.plot_folder = gui.add_folder("Loss curves")
            self.checkpoints = gui.add_markdown("")
            self.log = gui.add_markdown("")
        self.stage.on_update(lambda _: self._stage_changed())
        self.launch.on_click(lambda _: self._do(self._launch))
        self.cancel.on_click(lambda _: self._do(lambda: self.jobs.cancel(str(self.run.value))))
        self.run.on_update(lambda _: self._do(lambda: self.refresh(force=True)))
        self.reload()

    def _do(self, action: object) -> None:
        notify_errors(self.client, action)  # type: ignore[arg-type]

    def reload(self) -> None:
        """Refill the dataset, stage-1 run and run lists from disk."""
        datasets = tuple(self.data.names("datasets")) or (NONE,)
        self.dataset.options = datasets
        if self.dataset.value not in datasets:
            set_value(self.dataset, datasets[0])
        jobs = self.jobs.jobs()
        stage1 = tuple(j.name for j in jobs if j.stage == 1 and j.status == "finished") or (NONE,)
        self.init.options = stage1
        if self.init.value not in stage1:
            set_value(self.init, stage1[0])
        runs = tuple(j.name for j in jobs) or (NONE,)
        keep = self.run.value
        self.run.options = runs
        set_value(self.run, keep if keep in runs else runs[0])

    def _stage_changed(self) -> None:
        self.init.visible = self.stage.value == "2"
        self.reload()

    def _launch(self) -> None:
        dataset = str(self.dataset.value)
        if dataset == NONE:
            raise ValueError("there is no dataset yet: convert recordings in the Curate tab first")
        stage = int(self.stage.value)
        name = (
            str(self.name.value).strip()
            or f"{dataset}-{self.preset.value}-s{stage}-{time.strftime('%m%d-%H%M%S')}"
        )
        init = str(self.init.value) if stage == 2 and self.init.value != NONE else None
        job = self.jobs.launch(
            name,
            dataset,
            str(self.preset.value),
            stage,
            int(self.steps.value),
            init=init,
            extra_args=shlex.split(str(self.extra.value)),
        )
        set_value(self.name, "")
        self.reload()
        set_value(self.run, job.name)
        self.client.add_notification("Training started", job.name, color="green", auto_close_seconds=4)
        self.refresh(force=True)

    def refresh(self, *, force: bool = False) -> None:
        """Redraw the selected run (called by the app's loop about once a second); new datasets and runs
        (converted in another tab, launched from the command line) appear in the lists."""
        listed = (tuple(self.data.names("datasets")), tuple(self.data.names("runs")))
        if listed != self._listed:
            self._listed = listed
            self.reload()
        name = str(self.run.value)
        if name == NONE:
            self.summary.content = "No training runs yet."
            self.cancel.disabled = True
            return
        progress = self.jobs.progress(name)
        job = self.jobs.job(name)
        if (
            not force
            and progress.status not in ("running", "cancelling")
            and self._shown == f"{name}:{progress.status}"
        ):
            return
        self._shown = f"{name}:{progress.status}"
        steps = progress.steps or 0
        set_value(self.progress, 100.0 * progress.step / steps if steps else 0.0)
        losses = " · ".join(f"{k} {v:.4g}" for k, v in progress.losses.items())
        rate = "-" if progress.samples_per_s is None else f"{progress.samples_per_s:.1f} samples/s"
        self.summary.content = (
            f"**{job.status}** · step {progress.step}/{steps or '?'} · ETA {_duration(progress.eta_s)} · {rate} · "
            f"elapsed {_duration(progress.elapsed_s)}\n\n{job.preset} · stage {job.stage} · dataset `{job.dataset}`"
            + (f"\n\n{losses}" if losses else "")
            + (f"\n\n_{job.message}_" if job.message else "")
        )
        self.cancel.disabled = progress.status != "running"
        self._curves(name)
        points = self.jobs.checkpoints(name)
        self.checkpoints.content = "**Checkpoints** " + (
            ", ".join(
                f"`{c.name}`{' (latest)' if c.latest else ''} {c.size_bytes / 2**20:.0f} MiB" for c in points
            )
            or "none yet"
        )
        tail = self.jobs.log_tail(name, lines=12).replace("```", "'''")
        self.log.content = f"**Log**\n```\n{tail}\n```" if tail.strip() else ""

    def _curves(self, name: str) -> None:
        curves = self.jobs.curves(name)
        terms = tuple(sorted(curves))
        if not terms:
            return
        steps = np.array(sorted({s for series in curves.values() for s, _ in series}), dtype=np.float64)
        columns = []
        for term in terms:
            values = dict(curves[term])
            columns.append(np.array([values.get(int(s), np.nan) for s in steps], dtype=np.float64))
        data = (steps, *columns)
        if self._plot is None or self._plot_terms != terms:
            if self._plot is not None:
                self._plot.remove()
            with self.plot_folder:
                self._plot = self.client.gui.add_uplot(
                    data,
                    (
                        viser.uplot.Series(label="step"),
                        *(
                            viser.uplot.Series(label=t, stroke=COLOURS[i % len(COLOURS)])
                            for i, t in enumerate(terms)
                        ),
                    ),
                    title="loss per term",
                    scales={"x": {"time": False}, "y": {"distr": 3}},
                    aspect=1.6,
                )
            self._plot_terms = terms
        else:
            self._plot.data = data
