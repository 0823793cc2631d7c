"""The Curate tab of one browser tab: handles wired to the shared `Curation` session; no logic of its own.

Pick a source (a recording set or a dataset), filter its episodes, look at one (thumbnail strip, scrubber),
relabel, annotate, delete to the trash and restore; convert recordings into a dataset with a progress bar.
"""

from __future__ import annotations

import re
from typing import Any

import cv2
import numpy as np
import viser

from dataset.convert import ConvertOptions
from web.curate import Curation, EpisodeRow
from web.ui_record import notify_errors, set_value

ANY = "any"
SHEET_COLUMNS, SHEET_ROWS, THUMB = 4, 3, (160, 120)


def parse_selection(text: str, count: int) -> list[int]:
    """'all', or positions and ranges like '0, 2-4' of the listing -> sorted positions; ValueError otherwise."""
    text = text.strip().lower()
    if text in ("", "all"):
        return list(range(count))
    picked: set[int] = set()
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if match is None:
            raise ValueError(f"selection {text!r}: write 'all' or positions like 0, 2-4")
        low, high = int(match[1]), int(match[2] or match[1])
        if high < low or high >= count:
            raise ValueError(
                f"selection {part.strip()!r} is outside the {count} listed episodes (0-{count - 1})"
            )
        picked.update(range(low, high + 1))
    return sorted(picked)


def _label(row: EpisodeRow) -> str:
    return {"success": "✓ success", "failure": "✗ failure"}.get(row["label"], "unlabelled")


class CurateTab:
    def __init__(self, client: viser.ClientHandle, curation: Curation) -> None:
        self.client = client
        self.curation = curation
        self.rows: list[EpisodeRow] = []
        self.job: str | None = None
        self._seen: tuple[tuple[str, int], ...] = ()
        gui = client.gui
        with gui.add_folder("Source"):
            self.source = gui.add_dropdown("Source", ("(none)",))
            self.refresh_button = gui.add_button("Refresh", icon=viser.Icon.REFRESH)
            self.stats = gui.add_markdown("")
        with gui.add_folder("Filter"):
            self.f_task = gui.add_text("Task contains", "")
            self.f_label = gui.add_dropdown(
                "Label", (ANY, "success", "failure", "unlabelled"), initial_value=ANY
            )
            self.f_operator = gui.add_text("Operator", "")
            self.f_text = gui.add_text("Search notes / file", "")
            self.f_deleted = gui.add_checkbox("Show the trash", False)
        with gui.add_folder("Episodes"):
            self.listing = gui.add_markdown("")
            self.sheet = gui.add_image(np.zeros((THUMB[1], THUMB[0], 3), np.uint8), label="thumbnails")
            self.episode = gui.add_dropdown("Episode", ("(none)",))
        with gui.add_folder("Episode"):
            self.details = gui.add_markdown("")
            self.scrub = gui.add_slider("Time (s)", 0.0, 1.0, 0.05, 0.0)
            self.frame = gui.add_image(
                np.zeros((THUMB[1], THUMB[0] * 3, 3), np.uint8), label="front | wrist | tactile"
            )
            self.success = gui.add_button("Mark success", color="green", icon=viser.Icon.CHECK)
            self.failure = gui.add_button("Mark failure", color="red", icon=viser.Icon.X)
            self.unlabel = gui.add_button("Clear label")
            self.notes = gui.add_text("Notes", "")
            self.save_notes = gui.add_button("Save notes", icon=viser.Icon.DEVICE_FLOPPY)
            self.delete = gui.add_button("Delete to trash", icon=viser.Icon.TRASH)
            self.restore = gui.add_button("Restore from trash", icon=viser.Icon.RESTORE, visible=False)
        with gui.add_folder("Convert recordings to a dataset") as self.convert_folder:
            self.c_dataset = gui.add_text("Dataset name", "demos")
            self.c_selection = gui.add_text("Episodes (all, or 0, 2-4)", "all")
            self.c_gap = gui.add_dropdown(
                "On a gap", ("drop-span", "drop-episode"), initial_value="drop-span"
            )
            self.c_min_span = gui.add_number("Shortest span kept (s)", 1.0, min=0.0, max=60.0, step=0.5)
            self.convert = gui.add_button("Convert", color="blue", icon=viser.Icon.TRANSFORM)
            self.c_progress = gui.add_progress_bar(0.0, visible=False)
            self.c_status = gui.add_markdown("")

        self.refresh_button.on_click(lambda _: self._do(self.load_sources))
        self.source.on_update(lambda _: self._do(self.load_episodes))
        for handle in (self.f_task, self.f_label, self.f_operator, self.f_text, self.f_deleted):
            handle.on_update(lambda _: self._do(self.load_episodes))
        self.episode.on_update(lambda _: self._do(self.show_episode))
        self.scrub.on_update(lambda _: self._do(self.show_frame))
        self.success.on_click(lambda _: self._edit(lambda k, n, r: self.curation.relabel(k, n, r, True)))
        self.failure.on_click(lambda _: self._edit(lambda k, n, r: self.curation.relabel(k, n, r, False)))
        self.unlabel.on_click(lambda _: self._edit(lambda k, n, r: self.curation.relabel(k, n, r, None)))
        self.save_notes.on_click(
            lambda _: self._edit(lambda k, n, r: self.curation.annotate(k, n, r, notes=self.notes.value))
        )
        self.delete.on_click(
            lambda _: self._edit(lambda k, n, r: self.curation.delete(k, n, [r]), reload=True)
        )
        self.restore.on_click(
            lambda _: self._edit(lambda k, n, r: self.curation.restore(k, n, [r]), reload=True)
        )
        self.convert.on_click(lambda _: self._do(self.start_conversion))
        self._seen = self._fingerprint()
        self.load_sources()
        self._follow_latest_conversion()

    def _follow_latest_conversion(self) -> None:
        """A tab opened (or reloaded) during a conversion follows it; after one, it says how it ended."""
        latest = next(iter(self.curation.conversions()), None)
        if latest is None:
            return
        if latest["state"] in ("starting", "running"):
            self.job = str(latest["id"])
            self.c_progress.visible = True
            self.c_status.content = f"converting into `{latest['dataset']}` ..."
        elif latest["state"] == "done":
            self.c_status.content = f"**done**: {latest.get('summary', '')}"
        else:
            self.c_status.content = f"**{latest['state']}**: {latest.get('error') or ''}"

    # ---- helpers --------------------------------------------------------------------------------------------
    def _do(self, action: Any) -> None:
        notify_errors(self.client, action)

    def _selected_source(self) -> tuple[Any, str] | None:
        value = str(self.source.value)
        if "/" not in value:
            return None
        kind, name = value.split("/", 1)
        return kind, name

    def _selected_row(self) -> EpisodeRow | None:
        value = str(self.episode.value)
        match = re.match(r"^(\d+):", value)
        if match is None or int(match[1]) >= len(self.rows):
            return None
        return self.rows[int(match[1])]

    def _edit(self, action: Any, *, reload: bool = False) -> None:
        source, row = self._selected_source(), self._selected_row()
        if source is None or row is None:
            self.client.add_notification(
                "Not done", "choose an episode first", color="red", auto_close_seconds=4
            )
            return
        if notify_errors(self.client, lambda: action(source[0], source[1], row["ref"])):
            self.client.add_notification("Saved", f"{row['file']}", color="green", auto_close_seconds=2)
        self._do(self.load_episodes if reload else self.reload_keep_selection)

    # ---- loading --------------------------------------------------------------------------------------------
    def load_sources(self) -> None:
        options = [f"{s['kind']}/{s['name']}" for s in self.curation.sources()] or ["(none)"]
        current = str(self.source.value)
        self.source.options = tuple(options)
        set_value(self.source, current if current in options else options[0])
        self.reload_keep_selection()

    def load_episodes(self) -> None:
        source = self._selected_source()
        self.convert_folder.visible = source is not None and source[0] == "recordings"
        if source is None:
            self.rows = []
            self.listing.content = "No recordings or datasets yet: record an episode in the Record tab."
            self.stats.content = ""
            return
        kind, name = source
        label: Any = None if self.f_label.value == ANY else self.f_label.value
        self.rows = self.curation.episodes(
            kind,
            name,
            task=self.f_task.value or None,
            success=label,
            operator=self.f_operator.value or None,
            text=self.f_text.value or None,
            include_deleted=bool(self.f_deleted.value),
        )
        self._show_stats(kind, name)
        lines = ["| # | episode | s | task | operator | label | sync |", "|---|---|---|---|---|---|---|"]
        for i, row in enumerate(self.rows):
            trash = " (trash)" if row["deleted"] else ""
            lines.append(
                f"| {i} | `{row['file']}`{trash} | {row['duration_s']:.1f} | {row['task']} | {row['operator']} "
                f"| {_label(row)} | {row['sync']} |"
            )
        self.listing.content = "\n".join(lines) if self.rows else "No episode matches the filter."
        options = tuple(f"{i}: {row['file']}" for i, row in enumerate(self.rows)) or ("(none)",)
        self.episode.options = options
        set_value(self.episode, options[0])
        self._show_sheet(kind, name)
        self.show_episode()

    def reload_keep_selection(self) -> None:
        keep = str(self.episode.value)
        self.load_episodes()
        if keep in self.episode.options:
            set_value(self.episode, keep)
            self.show_episode()

    def _show_stats(self, kind: Any, name: str) -> None:
        stats = self.curation.stats(kind, name)
        rate = stats.get("success_rate")
        lines = [
            f"**{stats['episodes']} episodes** · {stats['duration_s'] / 60:.1f} min · success "
            f"{'-' if rate is None else f'{rate:.0%}'} ({stats['succeeded']}/{stats['labelled']} labelled)"
            f" · {stats['deleted']} in the trash",
            "",
            "| task | episodes | min | success |",
            "|---|---|---|---|",
        ]
        for task, t in stats["tasks"].items():
            r = t["success_rate"]
            lines.append(
                f"| {task} | {t['episodes']} | {t['duration_s'] / 60:.1f} | {'-' if r is None else f'{r:.0%}'} |"
            )
        self.stats.content = "\n".join(lines)

    def _show_sheet(self, kind: Any, name: str) -> None:
        """Up to 12 thumbnails in one image (one picture to send, not twelve)."""
        shown = self.rows[: SHEET_COLUMNS * SHEET_ROWS]
        if not shown:
            self.sheet.visible = False
            return
        w, h = THUMB
        rows = (len(shown) + SHEET_COLUMNS - 1) // SHEET_COLUMNS
        sheet = np.full((rows * h, SHEET_COLUMNS * w, 3), 32, np.uint8)
        for i, row in enumerate(shown):
            try:
                jpeg = self.curation.thumbnail(kind, name, row["ref"], width=w, deleted=row["deleted"])
                bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise ValueError("unreadable thumbnail")
                rgb = cv2.resize(np.ascontiguousarray(bgr[:, :, ::-1]), (w, h))
            except (ValueError, OSError, RuntimeError) as e:
                rgb = _unreadable(e)
            y, x = (i // SHEET_COLUMNS) * h, (i % SHEET_COLUMNS) * w
            sheet[y : y + h, x : x + w] = rgb
            cv2.putText(sheet, str(i), (x + 5, y + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        self.sheet.visible = True
        self.sheet.image = sheet

    def show_episode(self) -> None:
        row = self._selected_row()
        for handle in (self.success, self.failure, self.unlabel, self.save_notes, self.delete, self.scrub):
            handle.disabled = row is None
        if row is None:
            self.details.content = ""
            return
        tags = ", ".join(row["tags"]) or "-"
        problems = "; ".join(row["problems"])
        self.details.content = (
            f"`{row['file']}` · {row['duration_s']:.1f} s · {row['frames']} frames · {_label(row)} · sync "
            f"{row['sync']}{f' ({problems})' if problems else ''}\n\n*{row['instruction']}* · operator "
            f"{row['operator']} · tags {tags}"
        )
        set_value(self.notes, row["notes"])
        self.delete.visible = not row["deleted"]
        self.restore.visible = row["deleted"]
        self.scrub.max = max(0.1, round(row["duration_s"], 2))
        set_value(self.scrub, 0.0)
        self.show_frame()

    def show_frame(self) -> None:
        source, row = self._selected_source(), self._selected_row()
        if source is None or row is None:
            return
        t = float(self.scrub.value)
        views = []
        for camera in ("front", "wrist", "tactile"):
            try:  # an episode still being recorded (or damaged) has no frames to show yet: say so in its place
                image = self.curation.frame(
                    source[0], source[1], row["ref"], t_s=t, camera=camera, deleted=row["deleted"]
                )
                views.append(cv2.resize(image, THUMB))
            except (ValueError, OSError, RuntimeError) as e:
                views.append(_unreadable(e))
        self.frame.image = np.concatenate(views, axis=1)

    # ---- conversion -----------------------------------------------------------------------------------------
    def start_conversion(self) -> None:
        source = self._selected_source()
        if source is None or source[0] != "recordings":
            raise ValueError("choose a recording set to convert")
        picked = [self.rows[i] for i in parse_selection(str(self.c_selection.value), len(self.rows))]
        refs = [row["ref"] for row in picked if not row["deleted"]]
        if not refs:
            raise ValueError("no episodes selected (episodes in the trash are not converted)")
        options = ConvertOptions(on_gap=self.c_gap.value, min_span_s=float(self.c_min_span.value))  # type: ignore[arg-type]
        self.job = self.curation.start_conversion(
            source[1], refs, str(self.c_dataset.value).strip(), options=options
        )
        self.c_progress.visible = True
        set_value(self.c_progress, 0.0)
        self.c_status.content = f"converting {len(refs)} episode(s) into `{self.c_dataset.value}` ..."

    def _fingerprint(self) -> tuple[tuple[str, int], ...]:
        """Changes whenever an episode is added, edited or moved: atomic writes and renames touch the folders."""
        stamps = []
        for area in ("recordings", "datasets"):
            folder = self.curation.data.area(area)
            for path in (folder, *(folder / n for n in self.curation.data.names(area))):
                try:
                    stamps.append((str(path), path.stat().st_mtime_ns))
                except OSError:
                    continue
        return tuple(stamps)

    def refresh(self) -> None:
        """Show what changed on disk (the Record tab kept an episode, another tab edited one) and follow a
        running conversion; called by the app's loop about twice a second."""
        fingerprint = self._fingerprint()
        if fingerprint != self._seen:
            self._seen = fingerprint
            self.load_sources()
        if self.job is None:
            return
        job = self.curation.conversion(self.job)
        total = max(1, int(job.get("total") or 0))
        set_value(self.c_progress, 100.0 * int(job.get("done") or 0) / total)
        state = job["state"]
        if state in ("starting", "running"):
            self.c_status.content = (
                f"converting: {job.get('done', 0)}/{job.get('total', '?')} · {job.get('current') or ''}"
            )
            return
        self.job = None
        if state == "done":
            self.c_status.content = f"**done**: {job.get('summary', '')}"
            self.client.add_notification(
                "Converted", str(job.get("summary", "")), color="green", auto_close_seconds=5
            )
            self.load_sources()
        else:
            self.c_status.content = f"**{state}**: {job.get('error') or ''}"
        self.c_progress.visible = state != "done"


def _unreadable(error: Exception) -> np.ndarray:
    """A thumbnail-sized tile with the start of the error in red, where a picture could not be read."""
    w, h = THUMB
    tile = np.zeros((h, w, 3), np.uint8)
    cv2.putText(tile, str(error)[:24], (4, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 90, 90), 1)
    return tile
