"""`vtam`: the project's one command line. Subcommands are a contract other tools script against.

vtam app --port P --data DIR                                the browser app on the (simulated) rig
vtam record --out DIR --episodes N --seconds S --task NAME   record N episodes on the (simulated) rig
vtam record --recover FILE                                  repair a truncated episode in place
vtam doctor [--rig rig.toml]                                what hardware is connected, and what to fix
vtam eval --checkpoint RUN --trials N                       score a trained policy on the (simulated) rig
vtam serve-policy --checkpoint RUN --port P                 serve a policy to `vtam eval` / the app
"""

from __future__ import annotations

import dataclasses
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from vtam.episodes import Episodes
from vtam.evaluate import Eval, ServePolicy


@dataclass
class Record:
    """Record teleoperation episodes into one MCAP file each (the simulated rig unless --rig says otherwise)."""

    out: Path = Path("recordings")
    """Folder the episodes go into (created if missing); interrupted episodes in it are recovered first."""
    episodes: int = 1
    """How many episodes to record back to back."""
    seconds: float = 10.0
    """Length of each episode in seconds (the scripted sim operator needs about 10 s per pick and place)."""
    task: str = "pick_place_chip"
    """Task name, recorded in every episode and used in the file names."""
    instruction: str | None = None
    """The language instruction for the task (default: the sim task's own, e.g. the fragile chip's)."""
    operator: str | None = None
    """Who is recording (defaults to the login name)."""
    rig: Path | None = None
    """A rig TOML file naming the devices (default: the built-in simulated rig)."""
    seed: int | None = None
    """Seed of the simulated scenes (object placement, sensor noise); default: a fresh one, recorded."""
    reset_seconds: float = 0.0
    """Pause between episodes."""
    calibrate_tactile: bool = False
    """Capture the no-contact tactile reference at the start of the session (nothing may touch the gel),
    stored in <out>/calibration/ and written into every episode; later sessions in the folder reuse it. Without
    it, a reference already stored there is still used, else the converter picks contact-free frames itself."""
    jpeg_quality: int = 90
    """JPEG quality of the camera streams."""
    min_free_gb: float = 1.0
    """Refuse to start recording with less free disk than this."""
    recover: Path | None = None
    """Instead of recording: repair this truncated episode file in place (the original is kept aside)."""

    def run(self) -> int:
        from collect.config import ConfigError, RigConfig
        from collect.devices import DeviceError
        from collect.files import FolderLockedError, folder_lock
        from collect.recorder.recorder import RecorderError, RecorderSettings
        from collect.recorder.recover import RecoveryError
        from collect.session import SessionPlan, record_episodes, recover_episode
        from collect.sim.tasks import sim_task

        if self.recover is not None:
            try:
                # never "repair" a file that a recorder in that folder is still writing
                with folder_lock(self.recover.parent, what="recovery"):
                    report = recover_episode(self.recover)
            except (RecoveryError, FolderLockedError, OSError) as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            print(report.summary())
            return 0
        if self.episodes < 1 or self.seconds <= 0:
            print("error: --episodes must be >= 1 and --seconds > 0", file=sys.stderr)
            return 2
        if not 1 <= self.jpeg_quality <= 100:
            print("error: --jpeg-quality must be between 1 and 100", file=sys.stderr)
            return 2
        seed = self.seed if self.seed is not None else secrets.randbelow(2**31)
        try:
            rig = RigConfig.from_toml(self.rig) if self.rig is not None else RigConfig(seed=seed)
            if rig.simulated:  # a sim rig's TOML (other camera sizes) takes --seed as the default rig does
                rig = dataclasses.replace(rig, seed=seed)
            plan = SessionPlan(
                out=self.out,
                episodes=self.episodes,
                seconds=self.seconds,
                task=self.task,
                instruction=self.instruction or sim_task(self.task).instruction,
                seed=seed,
                reset_seconds=self.reset_seconds,
                calibrate_tactile=self.calibrate_tactile,
            )
            if self.operator is not None:
                plan.operator = self.operator
            settings = RecorderSettings(
                jpeg_quality=self.jpeg_quality, min_free_bytes=int(self.min_free_gb * 2**30)
            )
            results = record_episodes(plan, rig, settings)
        except (ConfigError, DeviceError, RecorderError, FolderLockedError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted: the episode in progress was kept", file=sys.stderr)
            return 130
        ok = sum(1 for r in results if r.outcome.stop_reason == "completed")
        print(f"recorded {ok}/{self.episodes} episodes into {self.out}")
        return 0 if ok == self.episodes else 1


@dataclass
class App:
    """The browser app: record, review, curate and train from one page (the simulated rig by default)."""

    port: int = 8080
    """Port to serve on; when it is taken the next free one is used and printed."""
    data: Path = Path("data")
    """Data root: recordings/, datasets/ and runs/ live under it (created if missing)."""
    host: str = "127.0.0.1"
    """Interface to bind. Anything but loopback exposes the rig's controls to the network and needs a token."""
    token: str | None = None
    """Access token every tab must enter first (default: $VTAM_APP_TOKEN; required unless host is loopback).
    The environment variable keeps it out of the process list."""
    rig: Path | None = None
    """A rig TOML file naming the devices (default: the built-in simulated rig)."""
    meshes: Path | None = None
    """A folder with UFACTORY's xArm6 meshes (xarm_description) to draw the arm with; default: primitives."""
    seed: int | None = None
    """Seed of the simulated scenes; default: a fresh one."""
    min_free_gb: float = 1.0
    """Refuse to start a recording with less free disk than this."""

    def run(self) -> int:
        import os
        import signal
        import threading

        from collect.config import ConfigError, RigConfig, TargetTeleopConfig
        from collect.devices import DeviceError
        from collect.files import FolderLockedError
        from collect.recorder.recorder import RecorderSettings
        from web.access import is_loopback
        from web.app import App, AppOptions
        from web.record import NotAllowed, app_rig

        seed = self.seed if self.seed is not None else secrets.randbelow(2**31)
        token = self.token if self.token is not None else os.environ.get("VTAM_APP_TOKEN") or None
        if token is not None and not token.strip():
            print(
                "error: the access token is empty: give a non-empty --token or VTAM_APP_TOKEN",
                file=sys.stderr,
            )
            return 2
        if not is_loopback(self.host):
            if token is None:
                print(
                    f"error: --host {self.host} serves the rig's controls to the network, so every tab must enter an "
                    "access token first: set one with VTAM_APP_TOKEN=... (keeps it out of the process list) or "
                    "--token TOKEN; make one with: python -c 'import secrets; print(secrets.token_urlsafe(16))'",
                    file=sys.stderr,
                )
                return 2
            print(
                f"warning: serving on {self.host}: the rig's controls are served to the network; every tab must "
                "enter the access token first",
                file=sys.stderr,
            )
        try:
            rig = RigConfig.from_toml(self.rig) if self.rig is not None else app_rig(seed)
            if not isinstance(rig.devices.get("teleop"), TargetTeleopConfig):
                print("note: the rig's teleop input is not the app's target input: the gizmo is view-only")
            options = AppOptions(
                data=self.data,
                host=self.host,
                port=self.port,
                rig=rig,
                meshes=self.meshes,
                settings=RecorderSettings(min_free_bytes=int(self.min_free_gb * 2**30)),
                token=token,
            )
            # before the URL is printed: whoever read it may stop the app at once (SIGTERM ends it as Ctrl-C)
            stop = threading.Event()
            signal.signal(signal.SIGTERM, lambda *_: stop.set())
            with App(options) as app:
                print(
                    f"vtam-studio is running at {app.url}  (data: {app.data.root}; Ctrl-C to quit)",
                    flush=True,
                )
                try:
                    while not stop.wait(0.5):
                        pass
                except KeyboardInterrupt:
                    pass
                print("stopping: an episode in progress is saved", flush=True)
        except (ConfigError, DeviceError, FolderLockedError, NotAllowed, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0


@dataclass
class Doctor:
    """List the rig hardware this machine sees (cameras, GelSight, arm, SpaceMouse), check libraries, udev
    rules and disk, measure each stream's real rate, and say what to fix. Exit 1 only when a device the
    --rig file names cannot be opened or read."""

    rig: Path | None = None
    """A rig TOML file: its xArm IPs are probed and its devices measured (default: whatever is detected)."""
    data: Path = Path("data")
    """Where recordings will go (its free disk is checked)."""
    seconds: float = 3.0
    """How long to measure each stream's rate (0: skip the measurement)."""

    def run(self) -> int:
        from collect.config import ConfigError, RigConfig
        from collect.doctor import run_doctor

        try:
            rig = RigConfig.from_toml(self.rig) if self.rig is not None else None
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        report = run_doctor(rig, self.data, seconds=self.seconds)
        print(report.format())
        return 1 if report.failed else 0


@dataclass
class Convert:
    """Convert recorded episodes (MCAP files or folders of them) into a LeRobot v3 dataset, all-or-nothing.

    Every stream is resampled onto one grid of capture times; the virtual force is computed from the tactile
    stream. A new dataset is created, or an existing one extended; until every episode is in, the dataset on
    disk stays exactly as it was. Episodes already in the dataset (same file content) are skipped.
    """

    episodes: tyro.conf.Positional[tuple[Path, ...]]
    """Episode files (.mcap) or folders holding them."""
    dataset: Path
    """The dataset folder to create or extend."""
    action_space: Literal["joint", "ee"] = "joint"
    """`joint`: absolute joint targets + gripper (7); `ee`: TCP position + 6-D rotation + gripper (10)."""
    on_gap: Literal["drop-episode", "drop-span"] = "drop-episode"
    """When a stream has a gap beyond tolerance: drop the whole episode, or keep the spans between gaps."""
    min_span_s: float = 2.0
    """With --on-gap drop-span: spans shorter than this are dropped too."""
    tolerance_ms: float | None = None
    """How far a stream's sample may lie from a grid tick before the tick counts as missing (default: from each
    stream's rate); a larger value bridges the stalls of a recording made on a busy machine."""
    force_method: str | None = None
    """Virtual-force estimator: paper (Farneback), dis, or markers (default: the benchmark's winner)."""
    codec: str = "h264"
    """Video codec, a CPU encoder: h264 (libx264), libsvtav1, hevc, libaom-av1. Never 'auto'."""
    preset: str | None = None
    """Encoder speed preset (h264 default: ultrafast, 2x real time on 2 cores; veryfast is ~1.6x smaller)."""
    crf: int | None = None
    """Encoder quality, lower is better (default: the codec's, h264 23)."""
    fps: int = 30
    """Frame rate of the dataset grid."""
    workers: int | None = None
    """Processes preparing episodes in parallel (default: one per core)."""

    def run(self) -> int:
        from dataset.convert import ConvertOptions, convert, find_episodes
        from dataset.episode import EpisodeError

        if not self.episodes:
            print("error: name at least one episode file or folder to convert", file=sys.stderr)
            return 2
        try:
            sources = find_episodes(list(self.episodes))
            options = ConvertOptions(
                fps=self.fps,
                action_space=self.action_space,
                on_gap=self.on_gap,
                min_span_s=self.min_span_s,
                tolerance_ms=self.tolerance_ms,
                force_method=self.force_method,
                codec=self.codec,
                preset=int(self.preset) if self.preset is not None and self.preset.isdigit() else self.preset,
                crf=self.crf,
                workers=self.workers,
            )
            report = convert(sources, self.dataset, options, progress=_progress)
        except (EpisodeError, ValueError, RuntimeError, OSError) as e:
            where = "".join(f" ({note})" for note in getattr(e, "__notes__", []))  # `convert` names the file
            print(f"\nerror: {e}{where}\nthe dataset at {self.dataset} was left as it was", file=sys.stderr)
            return 2
        except Exception as e:
            # a defect, not bad input: the operator still gets a message that names the file, not a traceback
            where = "".join(f" ({note})" for note in getattr(e, "__notes__", []))
            print(
                f"\nerror: unexpected {type(e).__name__}: {e}{where}\nthe dataset at {self.dataset} was left as it "
                "was; please report this, with the file it names",
                file=sys.stderr,
            )
            return 2
        except KeyboardInterrupt:
            print(f"\ninterrupted: the dataset at {self.dataset} was left as it was", file=sys.stderr)
            return 130
        print(report.summary())
        return 0 if report.converted or all(e.status == "skipped" for e in report.episodes) else 1


def _progress(name: str, done: int, total: int) -> None:
    width = 30
    filled = int(width * done / max(total, 1))
    end = "\n" if done == total else ""
    print(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {name[:40]:<40}", end=end, flush=True)


@dataclass
class View:
    """Export one episode to a Rerun recording (.rrd) and say how to open it.

    The camera and tactile images (a shear arrow on the tactile one), the virtual force, state and action
    plotted with their names, on one timeline of capture time. TARGET is an episode file (.mcap) or a LeRobot
    dataset folder (choose the episode with --episode). Open the result with `rerun FILE.rrd`, or pass --serve.
    """

    target: tyro.conf.Positional[Path]
    """An episode file (.mcap) or a dataset folder (one with meta/info.json)."""
    episode: int | None = None
    """With a dataset folder: which episode to show (0-based)."""
    out: Path | None = None
    """The .rrd to write, or a folder for it (default: <episode>.rrd or <dataset>_episode_<n>.rrd, here)."""
    serve: bool = False
    """Then host the recording in a web viewer on 127.0.0.1 until Ctrl-C."""
    port: int = 9876
    """With --serve: the viewer's gRPC port (the page itself is on --web-port)."""
    web_port: int = 9090
    """With --serve: the HTTP port of the web viewer page."""
    force_method: str | None = None
    """MCAP episodes: the virtual-force estimator (paper, dis, markers; default: the benchmark's winner)."""

    def run(self) -> int:
        from dataset.view import view

        try:
            view(
                self.target,
                episode=self.episode,
                out=self.out,
                serve=self.serve,
                port=self.port,
                web_port=self.web_port,
                force_method=self.force_method,
            )
        except (ValueError, RuntimeError, OSError) as e:  # EpisodeError is a ValueError
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0


@dataclass
class Train:
    """Train VTAM on a dataset from `vtam convert`: stage 1 (video backbone) or stage 2 (action expert).

    `vtam train --preset tiny --dataset PATH --stage 1 --steps N --out DIR`, then
    `vtam train --preset tiny --dataset PATH --stage 2 --init DIR --steps N --out DIR2`. Presets: tiny, cpu,
    small, paper, and paper's ablations vision-only, late-fusion, no-force-reg; `--ablation NAME` makes any
    preset one of those ablations (`--preset cpu --ablation vision-only`); any field can be overridden
    (`vtam train --preset tiny --help` lists them all with the preset's values).
    """

    preset: str = "paper"
    """The named configuration to start from."""
    ablation: str = "none"
    """One of the paper's ablations applied to the preset: none, vision-only, late-fusion, no-force-reg."""


@dataclass
class TrainVae:
    """Train the learned VAE (presets with model.vae = "learned", e.g. cpu) on a dataset's own frames, before
    stage 1: `vtam train-vae --preset cpu --dataset PATH`. Cached beside the dataset (`vtam train` reuses it,
    and trains it itself when missing); prints the held-out reconstruction error and where the PNGs are."""

    preset: str = "cpu"
    """The named configuration to start from (its data and autoencoder fields apply)."""


def _train_config(args: list[str], command: str) -> Any:
    """The TrainConfig of `vtam train`-style arguments, or an exit status after printing the error."""
    from train.config import PRESETS, ConfigError, TrainConfig, preset, stage_defaults, with_ablation

    # --preset and --ablation pick the defaults, so they are read before tyro parses the rest against them
    chosen = {"--preset": "paper" if command == "train" else "cpu", "--ablation": "none"}
    rest: list[str] = []
    it = iter(args)
    for arg in it:
        flag, eq, value = arg.partition("=")
        if flag in chosen:
            chosen[flag] = value if eq else next(it, "")
        else:
            rest.append(arg)
    name, ablation = chosen["--preset"], chosen["--ablation"]
    if name not in PRESETS:
        print(f"error: unknown preset {name!r}; choose one of {', '.join(PRESETS)}", file=sys.stderr)
        return 2
    try:
        default = with_ablation(preset(name), ablation) if ablation != "none" else preset(name)
        prog = f"vtam {command} --preset {name}" + (f" --ablation {ablation}" if ablation != "none" else "")
        return stage_defaults(tyro.cli(TrainConfig, default=default, args=rest, prog=prog))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def train_main(args: list[str]) -> int:
    """`vtam train`: the preset named by --preset supplies the defaults every other option overrides."""
    config = _train_config(args, "train")
    if isinstance(config, int):
        return config
    from train.loop import train

    try:
        last = train(config)
    except (ValueError, FileNotFoundError, FloatingPointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted (the line above says what was saved); continue with --resume", file=sys.stderr)
        return 130
    print(f"done: {last}")
    return 0


def train_vae_main(args: list[str]) -> int:
    """`vtam train-vae`: train (or find) the learned VAE of a dataset and report its reconstruction error."""
    config = _train_config(args, "train-vae")
    if isinstance(config, int):
        return config
    if config.model.vae != "learned":
        print(
            f"error: preset {config.preset!r} uses the {config.model.vae!r} VAE; train-vae trains the learned one "
            "(--preset cpu, or --model.vae learned)",
            file=sys.stderr,
        )
        return 2
    if config.dataset is None:
        print("error: name the dataset: --dataset PATH (made by `vtam convert`)", file=sys.stderr)
        return 2
    from train.autoencoder import train_autoencoder
    from train.data import check_dataset
    from train.loop import cache_folder

    try:
        report = train_autoencoder(
            config, check_dataset(config, config.dataset), cache_folder(config), log=print
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report.summary())
    print(f"reconstructions (originals above, reconstructions below): {report.folder}/reconstruction_*.png")
    return 0


Command = (
    Annotated[App, tyro.conf.subcommand("app")]
    | Annotated[Record, tyro.conf.subcommand("record")]
    | Annotated[Convert, tyro.conf.subcommand("convert")]
    | Annotated[Episodes, tyro.conf.subcommand("episodes")]
    | Annotated[View, tyro.conf.subcommand("view")]
    | Annotated[Train, tyro.conf.subcommand("train")]
    | Annotated[TrainVae, tyro.conf.subcommand("train-vae")]
    | Annotated[Doctor, tyro.conf.subcommand("doctor")]
    | Annotated[Eval, tyro.conf.subcommand("eval")]
    | Annotated[ServePolicy, tyro.conf.subcommand("serve-policy")]
)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["train"]:
        sys.exit(train_main(args[1:]))
    if args[:1] == ["train-vae"]:
        sys.exit(train_vae_main(args[1:]))
    command: App | Record | Convert | Episodes | View | Doctor | Eval | ServePolicy
    command = tyro.cli(Command, args=args, prog="vtam")  # type: ignore[assignment]
    sys.exit(command.run())
