"""The whole loop on the sim rig, one command, one table: record demos, convert, train every model variant, and
score each on evaluation seeds it never saw (issue 16's proof that policies trained here do the task).

    PYTHONPATH=. .venv/bin/python -m bench.closed_loop --work runs/closed-loop            # the default: hours
    PYTHONPATH=. .venv/bin/python -m bench.closed_loop --work runs/cl-quick --quick       # under 30 minutes
    PYTHONPATH=. .venv/bin/python -m bench.closed_loop --work runs/closed-loop --only vtam --only act

Phases, each through the project's own commands (`vtam record`, `vtam convert`, `vtam train`, `vtam eval`) as a
user would run them, each resumable (rerunning skips what is done and valid, and finishes what is not):

1. demos: `--demos` scripted demos per task variant (`pick_place_chip`, `pick_place_chip_fragile`; the sim's
   scripted operator, touch-aware on the fragile chip), scene seeds `seed * 100003 + index` with `--seed`
   (never the evaluation seeds, which start at 1000000);
2. convert: all demos into one LeRobot dataset (both tasks, conditioned on their instructions);
3. train: stage I then stage II per model variant, each stage for `--minutes-per-stage` of wall time from its
   first step (the trainer is stopped with Ctrl-C at the deadline and saves its checkpoint) or `--steps`,
   whichever comes first; the latent cache a stage builds before its first step is timed apart (the table's
   "+N min cache"), as the learned VAE is: it is built once and every later stage reuses it.
   Variants share what they can: no force regularisation reuses VTAM's stage I, late fusion vision-only's;
4. eval: `--trials` trials per task variant and model variant with the `vtam eval` protocol at 1 Hz
   replanning, on evaluation seeds 1000000 + k;
5. the table: task variant x model variant, successes / trials with the Wilson 95% interval, failure causes,
   training steps and wall time per stage, policy latency; printed and written to <work>/results.md and .csv.

The task's parameters (the fragile chip's hidden ranges) and this run's configuration are written to
<work>/params.json, so a table always says what it measured.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import tyro
from tqdm import tqdm

from collect.eval.protocol import EVAL_SEED
from collect.eval.results import wilson_interval
from collect.files import write_json_atomic, write_text_atomic
from collect.recorder.episode import read_sidecar
from collect.recorder.recover import is_complete
from collect.sim.tasks import SIM_TASKS, task_parameters
from dataset.convert import read_index

Variant = Literal["vtam", "vision-only", "late-fusion", "no-force-reg"]
VARIANTS: tuple[Variant, ...] = ("vtam", "vision-only", "late-fusion", "no-force-reg")
# a variant's stage I: the backbone it shares (VTAM's sees the tactile view; vision-only's does not)
STAGE1_OF: dict[Variant, Variant] = {
    "vtam": "vtam",
    "no-force-reg": "vtam",
    "vision-only": "vision-only",
    "late-fusion": "vision-only",
}
ABLATION: dict[Variant, str | None] = {
    "vtam": None,
    "vision-only": "vision-only",
    "late-fusion": "late-fusion",
    "no-force-reg": "no-force-reg",
}


@dataclass
class Args:
    work: Path = Path("runs/closed-loop")  # everything the bench makes; rerun with the same --work to resume
    tasks: tuple[str, ...] = (
        "pick_place_chip",
        "pick_place_chip_fragile",
    )  # task variants (collect.sim.tasks)
    only: tuple[
        str, ...
    ] = ()  # model variants to run (vtam, vision-only, late-fusion, no-force-reg); all if empty
    demos: int = 50  # per task variant
    demo_seconds: float = 40.0  # the longest a demo may take (it ends 1 s after the sim's verdict)
    trials: int = 20  # per task variant and model variant
    trial_seconds: float = 40.0
    preset: str = "cpu"  # the trainer's preset for every variant (its ablations are applied with --ablation)
    # training wall time of each stage, from its first step (the latent cache built before it is timed apart)
    minutes_per_stage: float = 17.0
    steps: int = 1_000_000  # a stage also ends after this many steps
    replan_s: float = 1.0  # the paper's 1 Hz inference
    # the sim cameras' size for demos and trials (work/rig.toml): the cpu preset sees 64x64 and ACT the dataset's
    # own size, so 160x120 keeps what they see while rendering, conversion and ACT cost a sixteenth of 640x480
    camera_width: int = 160
    camera_height: int = 120
    seed: int = 7  # demo scene seeds (never the evaluation seeds)
    device: str = "cpu"  # where the policies run during evaluation
    quick: bool = False  # a configuration that runs in under 30 minutes: few demos, trials and minutes
    # extra `vtam train` options for every stage and the learned VAE (e.g. --optim.batch-size 8)
    train_args: tuple[str, ...] = ()
    act: bool = (
        True  # the peer: lerobot's ACT, trained by lerobot-train on the same dataset for VTAM's two stages'
    )
    # wall time, driven through the same protocol (`vtam eval --lerobot-policy`)
    act_args: tuple[str, ...] = ("--batch_size=8", "--policy.chunk_size=54", "--policy.n_action_steps=54")
    # `vtam convert` options: a gap (the sim starved on a busy machine) drops its span, not the whole demo
    convert_args: tuple[str, ...] = ("--on-gap", "drop-span")

    def __post_init__(self) -> None:
        unknown = [t for t in self.tasks if t not in SIM_TASKS]
        if unknown or not self.tasks:
            raise SystemExit(f"error: unknown task {unknown}; the sim models {', '.join(SIM_TASKS)}")
        bad = [v for v in self.only if v not in (*VARIANTS, "act")]
        if bad:
            raise SystemExit(f"error: unknown variant {bad}; choose from {', '.join(VARIANTS)}, act")
        if self.quick:
            self.demos, self.trials, self.minutes_per_stage = min(self.demos, 6), min(self.trials, 3), 2.0
        if self.demos < 1 or self.trials < 1 or self.minutes_per_stage <= 0:
            raise SystemExit("error: --demos and --trials must be >= 1 and --minutes-per-stage > 0")

    @property
    def variants(self) -> tuple[Variant, ...]:
        return tuple(v for v in VARIANTS if not self.only or v in self.only)

    @property
    def run_act(self) -> bool:
        return self.act and (not self.only or "act" in self.only)


@dataclass
class StageRecord:
    """What a finished training stage left: its checkpoint, steps and wall time (<run>/bench-stage.json)."""

    checkpoint: str
    steps: int
    wall_s: float  # training: from the trainer's first step to its end (the --minutes-per-stage budget)
    stopped_by: str  # "time" or "steps"
    prep_s: float = (
        0.0  # before the first step: the latent cache (built once, reused by later stages), set-up
    )


@dataclass
class Cell:
    task: str
    variant: str
    successes: int = 0
    trials: int = 0
    causes: dict[str, int] = field(default_factory=dict)
    latency_ms: float | None = None  # median chunk latency over the trials
    held: float | None = None  # median share of ticks held


def vtam(*args: str) -> list[str]:
    return [sys.executable, "-m", "vtam", *args]


def run(cmd: list[str], log: Path, *, poll: Callable[[], object] = lambda: None) -> None:
    """Run one of the project's commands, its output appended to `log`, calling `poll` every 2 s while it runs
    (a progress bar counts what it made so far); a failure stops the bench, naming it."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as out:
        out.write(f"$ {' '.join(cmd)}\n")
        out.flush()
        child = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        while child.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(timeout=2.0)
            poll()
    if child.returncode != 0:
        tail = log.read_text().splitlines()[-15:]
        raise SystemExit(
            f"error: {' '.join(cmd[2:4])} failed ({child.returncode}); see {log}:\n" + "\n".join(tail)
        )


# ---- 1. demos ------------------------------------------------------------------------------------------------
def rig_file(args: Args) -> Path:
    """The sim rig of the demos and the trials, as a rig TOML (`vtam record --rig`, `vtam eval --rig`)."""
    camera = f'type = "sim-camera"\nwidth = {args.camera_width}\nheight = {args.camera_height}\n'
    devices = {"front": camera, "wrist": camera, "tactile": 'type = "sim-gelsight"\n'}
    devices |= {
        "arm": 'type = "sim-xarm6"\n',
        "gripper": 'type = "sim-gripper"\n',
        "teleop": 'type = "scripted"\n',
    }
    text = 'name = "bench-sim"\n' + "".join(f"[devices.{role}]\n{body}" for role, body in devices.items())
    path = args.work / "rig.toml"
    if not path.is_file() or path.read_text() != text:
        write_text_atomic(path, text)
    return path


def complete_episodes(folder: Path) -> list[Path]:
    return [p for p in sorted(folder.glob("*.mcap")) if is_complete(p)] if folder.is_dir() else []


def record_demos(args: Args) -> None:
    for t, task in enumerate(args.tasks):
        folder = args.work / "demos" / task
        have = len(complete_episodes(folder))
        bar = tqdm(total=args.demos, initial=min(have, args.demos), desc=f"demos {task}", unit="demo")

        def count(folder: Path = folder, bar: tqdm = bar) -> None:
            bar.n = min(len(complete_episodes(folder)), args.demos)
            bar.refresh()

        while have < args.demos:
            # scene seeds are `seed * 100003 + index` with the index counted from 0 in each call, so a resumed
            # call gets a seed of its own (never near the evaluation seeds 1000000 + k)
            seed = (args.seed * 10 + t) * 100_000 + have
            run(
                vtam(
                    "record",
                    "--out",
                    str(folder),
                    "--episodes",
                    str(args.demos - have),
                    "--seconds",
                    str(args.demo_seconds),
                    "--task",
                    task,
                    "--instruction",
                    SIM_TASKS[task].instruction,
                    "--seed",
                    str(seed),
                    "--rig",
                    str(rig_file(args)),
                ),
                args.work / "logs" / f"record-{task}.log",
                poll=count,
            )
            have = len(complete_episodes(folder))
            count()
        bar.close()


# ---- 2. convert ----------------------------------------------------------------------------------------------
def dataset_path(args: Args) -> Path:
    return args.work / "datasets" / "demos"


def convert(args: Args) -> None:
    # converting a file already in the dataset is a no-op (its sha256 is recorded), so rerunning finishes a
    # conversion that was cut short and changes nothing otherwise
    sources = [str(args.work / "demos" / task) for task in args.tasks]
    demos = {p.name for task in args.tasks for p in complete_episodes(args.work / "demos" / task)}
    root = dataset_path(args)
    converted = {Path(str(r["source"])).name for r in read_index(root)} if root.is_dir() else set()
    marker = args.work / "datasets" / "bench-convert.json"  # the demos a finished conversion was given
    tried = set(json.loads(marker.read_text())["demos"]) if marker.is_file() else set()
    if demos <= converted | tried:
        return  # each demo is in the dataset, or the converter refused it already (its log says why)
    with tqdm(total=1, desc="convert", unit="dataset") as bar:
        run(
            vtam("convert", *sources, "--dataset", str(root), *args.convert_args),
            args.work / "logs" / "convert.log",
        )
        write_json_atomic(marker, {"demos": sorted(demos)})
        bar.update(1)


# ---- 3. train ------------------------------------------------------------------------------------------------
def train_vae(args: Args) -> float | None:
    """The learned VAE of presets that use one (cpu), trained once on the dataset's frames before stage I and
    cached beside it (`vtam train-vae` finds it the next time); its wall time, None for other presets."""
    from train.config import preset  # the bench's only use of the trainer's config

    if preset(args.preset).model.vae != "learned":
        return None
    marker = args.work / "runs" / "bench-vae.json"
    if marker.is_file():
        recorded = json.loads(marker.read_text())["wall_s"]
        return None if recorded is None else float(recorded)
    log = args.work / "logs" / "train-vae.log"
    with tqdm(total=1, desc="train the learned VAE", unit="vae") as bar:
        # with the stages' options: a VAE option there (e.g. --model.learned-vae-patch 2) is the VAE's as well
        cmd = vtam(
            "train-vae", "--preset", args.preset, "--dataset", str(dataset_path(args)), *args.train_args
        )
        run(cmd, log)
        bar.update(1)
    # the trainer's own figure ("learned VAE trained in N s"), from this run or one an interrupted bench started
    trained = re.findall(r"learned VAE trained in (\d+) s", log.read_text())
    wall = float(trained[-1]) if trained else None
    marker.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker, {"wall_s": wall})
    return wall


def stage_dir(args: Args, variant: Variant, stage: int) -> Path:
    owner = STAGE1_OF[variant] if stage == 1 else variant
    return args.work / "runs" / owner / f"stage{stage}"


def stage_record(run_dir: Path) -> StageRecord | None:
    """The record of a finished stage whose checkpoint is still there (else None: train it, or finish it)."""
    path = run_dir / "bench-stage.json"
    try:
        record = StageRecord(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None
    return record if (Path(record.checkpoint) / "model.safetensors").is_file() else None


def latest_checkpoint(run_dir: Path) -> Path | None:
    steps = sorted(
        (p for p in (run_dir / "checkpoints").glob("step_*") if (p / "model.safetensors").is_file()),
        key=lambda p: int(p.name.removeprefix("step_")),
    )
    return steps[-1] if steps else None


def metrics_size(run_dir: Path) -> int:
    try:
        return (run_dir / "metrics.jsonl").stat().st_size
    except OSError:
        return 0


def logged_steps(run_dir: Path, since: int = 0) -> int:
    """The step of the trainer's latest metrics line written past byte `since` (0: none). A resumed run logs on
    from its checkpoint's step, below what a killed run may have logged past it, so only new lines count."""
    last = 0
    try:
        with (run_dir / "metrics.jsonl").open("rb") as f:
            f.seek(since)
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return 0
    for line in lines:
        try:
            last = int(json.loads(line).get("step", 0))
        except (ValueError, AttributeError):
            continue  # a line a killed run left half-written
    return last


def train_stage(args: Args, variant: Variant, stage: int) -> StageRecord:
    run_dir = stage_dir(args, variant, stage)
    done = stage_record(run_dir)
    if done is not None:
        return done
    spent_path = run_dir / "bench-spent.json"  # wall time this stage already had, over earlier sittings
    spent = json.loads(spent_path.read_text())["wall_s"] if spent_path.is_file() else 0.0
    budget = args.minutes_per_stage * 60.0 - spent
    cmd = vtam("train", "--preset", args.preset, "--stage", str(stage), "--dataset", str(dataset_path(args)))
    ablation = ABLATION[STAGE1_OF[variant] if stage == 1 else variant]
    if ablation is not None:
        cmd += ["--ablation", ablation]
    cmd += ["--out", str(run_dir), "--steps", str(args.steps), *args.train_args]
    if latest_checkpoint(run_dir) is not None:
        cmd.append("--resume")
    elif stage == 2:
        init = stage_record(stage_dir(args, variant, 1))
        assert init is not None, "stage II starts after its stage I"
        cmd += ["--init", init.checkpoint]
    log = args.work / "logs" / f"train-{run_dir.parent.name}-stage{stage}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    stopped_by = "steps"
    t0 = time.monotonic()
    desc = f"train {run_dir.parent.name} stage {stage}"
    since = metrics_size(run_dir)  # what earlier sittings logged: only this run's lines start its clock
    started: float | None = (
        None  # when the trainer logged a step: the budget runs from there, not through the
    )
    # latent cache it builds first (on 100 demos a quarter of an hour on 2 cores, once for every stage)
    with log.open("a") as out, tqdm(total=round(budget), desc=desc, unit="s") as bar:
        out.write(f"$ {' '.join(cmd)}\n")
        out.flush()
        child = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        interrupted = False
        while child.poll() is None:
            time.sleep(2.0)
            step = logged_steps(run_dir, since)
            if started is None and step > 0:
                started = time.monotonic()
            elapsed = 0.0 if started is None else time.monotonic() - started
            bar.n = min(round(elapsed), bar.total)
            bar.set_postfix(step=step, prep=f"{(started or time.monotonic()) - t0:.0f}s")
            if elapsed >= budget and not interrupted:
                os.killpg(child.pid, signal.SIGINT)  # Ctrl-C: the trainer finishes the step and saves
                interrupted, stopped_by = True, "time"
        end = time.monotonic()
        wall = spent + (end - started if started is not None else 0.0)
        prep = (started if started is not None else end) - t0
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(spent_path, {"wall_s": wall})
    checkpoint = latest_checkpoint(run_dir)
    if checkpoint is None or (child.returncode != 0 and not interrupted):
        tail = "\n".join(log.read_text().splitlines()[-15:])
        raise SystemExit(f"error: {desc} failed ({child.returncode}); see {log}:\n{tail}")
    record = StageRecord(str(checkpoint), int(checkpoint.name.removeprefix("step_")), wall, stopped_by, prep)
    write_json_atomic(run_dir / "bench-stage.json", asdict(record))
    return record


def train_act(args: Args) -> StageRecord:
    """lerobot-train's ACT on the bench's dataset for as long as VTAM's two stages together, saving every
    `save_freq` steps; stopped at the deadline (the newest saved checkpoint counts), resumed with lerobot's own
    --resume after an interruption."""
    out = args.work / "runs" / "act"
    done = out / "bench-stage.json"
    if done.is_file():
        record = StageRecord(**json.loads(done.read_text()))
        if (Path(record.checkpoint) / "model.safetensors").is_file():
            return record
    spent_path = out.parent / "act-spent.json"
    spent = json.loads(spent_path.read_text())["wall_s"] if spent_path.is_file() else 0.0
    budget = 2 * args.minutes_per_stage * 60.0 - spent
    last = out / "checkpoints" / "last" / "pretrained_model"
    lerobot_train = str(Path(sys.executable).parent / "lerobot-train")
    if (last / "train_config.json").is_file():
        cmd = [lerobot_train, "--resume=true", f"--config_path={last / 'train_config.json'}"]
    else:
        cmd = [
            lerobot_train,
            "--dataset.repo_id=local/demos",
            f"--dataset.root={dataset_path(args)}",
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null",  # no ImageNet weights can be downloaded here
            "--num_workers=0",
            f"--steps={args.steps}",
            "--save_freq=100",
            "--log_freq=10",
            "--wandb.enable=false",
            f"--output_dir={out}",
            *args.act_args,
        ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(args.work / "hf")}
    log = args.work / "logs" / "train-act.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    stopped_by = "steps"
    t0 = time.monotonic()
    with (
        log.open("a") as output,
        tqdm(total=round(budget), desc="train act (lerobot-train)", unit="s") as bar,
    ):
        output.write(f"$ {' '.join(cmd)}\n")
        output.flush()
        child = subprocess.Popen(
            cmd, stdout=output, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        stopping = False
        while child.poll() is None:
            time.sleep(2.0)
            elapsed = time.monotonic() - t0
            bar.n = min(round(elapsed), bar.total)
            bar.refresh()
            if elapsed >= budget and not stopping:
                os.killpg(child.pid, signal.SIGTERM)
                stopping, stopped_by = True, "time"
    wall = spent + time.monotonic() - t0
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(spent_path, {"wall_s": wall})
    saved = sorted(p for p in (out / "checkpoints").glob("[0-9]*") if (p / "pretrained_model").is_dir())
    if not saved or (child.returncode != 0 and not stopping):
        tail = "\n".join(log.read_text().splitlines()[-15:])
        raise SystemExit(
            f"error: lerobot-train failed ({child.returncode}) or saved nothing; see {log}:\n{tail}"
        )
    record = StageRecord(str(saved[-1] / "pretrained_model"), int(saved[-1].name), wall, stopped_by)
    write_json_atomic(done, asdict(record))
    return record


# ---- 4. eval -------------------------------------------------------------------------------------------------
def eval_dir(args: Args, task: str, variant: str) -> Path:
    return args.work / "eval" / task / variant


def trial_sidecars(folder: Path) -> list[dict[str, Any]]:
    out = []
    for mcap in sorted(folder.glob("*.mcap")) if folder.is_dir() else []:
        sidecar = read_sidecar(mcap)
        extra = ((sidecar or {}).get("episode") or {}).get("extra") or {}
        if sidecar is not None and extra.get("kind") == "eval" and sidecar.get("status") != "recording":
            out.append(sidecar)
    return out


def evaluate(args: Args, task: str, variant: str, checkpoint: str, *, lerobot: bool = False) -> None:
    folder = eval_dir(args, task, variant)
    have = len(trial_sidecars(folder))
    if have >= args.trials:
        return
    with tqdm(total=args.trials, initial=have, desc=f"eval {variant} on {task}", unit="trial") as bar:
        run(
            vtam(
                "eval",
                "--lerobot-policy" if lerobot else "--checkpoint",
                checkpoint,
                "--out",
                str(folder),
                "--trials",
                str(args.trials - have),
                "--seconds",
                str(args.trial_seconds),
                "--task",
                task,
                "--instruction",
                SIM_TASKS[task].instruction,
                "--label",
                variant,
                "--seed",
                str(EVAL_SEED + have),  # trial k of the protocol always gets scene 1000000 + k
                "--replan-s",
                str(args.replan_s),
                "--device",
                args.device,
                "--rig",
                str(rig_file(args)),
            ),
            args.work / "logs" / f"eval-{task}-{variant}.log",
            poll=lambda: bar.update(min(len(trial_sidecars(folder)), args.trials) - bar.n),
        )
        bar.update(min(len(trial_sidecars(folder)), args.trials) - bar.n)


# ---- 5. the table --------------------------------------------------------------------------------------------
_LATENCY = re.compile(r"latency median (\d+) ms")
_HELD = re.compile(r"ticks held \((\d+(?:\.\d+)?)%\)")


def failure_cause(outcome: dict[str, object]) -> str:
    notes = str(outcome.get("notes") or "")
    verdict = notes.rpartition("sim: ")[2].split(";")[0].strip() if "sim: " in notes else ""
    if verdict in ("crushed", "dropped", "never grasped"):
        return verdict
    if outcome.get("stop_reason") not in (None, "completed"):
        return str(outcome.get("stop_reason"))
    return "timed out"


def cell(args: Args, task: str, variant: str) -> Cell:
    result = Cell(task, variant)
    latencies, held = [], []
    for sidecar in trial_sidecars(eval_dir(args, task, variant))[: args.trials]:
        outcome = sidecar.get("outcome") or {}
        assert isinstance(outcome, dict)
        result.trials += 1
        if outcome.get("success"):
            result.successes += 1
        else:
            cause = failure_cause(outcome)
            result.causes[cause] = result.causes.get(cause, 0) + 1
        notes = str(outcome.get("notes") or "")
        if m := _LATENCY.search(notes):
            latencies.append(float(m.group(1)))
        if m := _HELD.search(notes):
            held.append(float(m.group(1)))
    result.latency_ms = sorted(latencies)[len(latencies) // 2] if latencies else None
    result.held = sorted(held)[len(held) // 2] if held else None
    return result


def rate(c: Cell) -> str:
    if not c.trials:
        return "-"
    lo, hi = wilson_interval(c.successes, c.trials)
    return f"{c.successes}/{c.trials} ({100 * c.successes / c.trials:.0f}%, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%)"


def tables(args: Args, stages: dict[tuple[str, int], StageRecord], cells: list[Cell]) -> tuple[str, str]:
    lines = [
        "| task | model | success | failures | stage I | stage II | latency | held |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = io.StringIO()
    writer = csv.writer(rows)
    header = ["task", "model", "successes", "trials", "wilson_low", "wilson_high", "failures"]
    writer.writerow(
        [*header, "stage1_steps", "stage1_wall_s", "stage2_steps", "stage2_wall_s", "latency_ms", "held"]
    )
    for c in cells:
        s1 = stages.get((STAGE1_OF[c.variant], 1)) if c.variant in STAGE1_OF else None
        s2 = stages.get((c.variant, 2))
        causes = ", ".join(f"{n} {k}" for k, n in Counter(c.causes).most_common()) or "none"

        def stage(s: StageRecord | None) -> str:
            if s is None:
                return "-"
            prep = f" (+{s.prep_s / 60:.0f} min cache)" if s.prep_s >= 60 else ""
            return f"{s.steps} steps, {s.wall_s / 60:.0f} min{prep}"

        latency = "-" if c.latency_ms is None else f"{c.latency_ms:.0f} ms"
        held = "-" if c.held is None else f"{c.held:.1f}%"
        lines.append(
            f"| {c.task} | {c.variant} | {rate(c)} | {causes} | {stage(s1)} | {stage(s2)} | {latency} | {held} |"
        )
        lo, hi = wilson_interval(c.successes, c.trials) if c.trials else (0.0, 0.0)
        stage_cells: list[object] = [s1.steps if s1 else "", f"{s1.wall_s:.0f}" if s1 else ""]
        stage_cells += [
            s2.steps if s2 else "",
            f"{s2.wall_s:.0f}" if s2 else "",
            c.latency_ms or "",
            c.held or "",
        ]
        writer.writerow(
            [c.task, c.variant, c.successes, c.trials, f"{lo:.3f}", f"{hi:.3f}", causes, *stage_cells]
        )
    return "\n".join(lines) + "\n", rows.getvalue()


def main(args: Args) -> int:
    args.work.mkdir(parents=True, exist_ok=True)
    params = {"args": {k: str(v) for k, v in asdict(args).items()}, "fragile_task": task_parameters()}
    write_json_atomic(args.work / "params.json", params)
    print("the fragile chip's hidden ranges:", json.dumps(task_parameters()), flush=True)
    record_demos(args)
    convert(args)
    vae_s = train_vae(args) if args.variants else None  # ACT alone (--only act) needs no VAE
    stages: dict[tuple[str, int], StageRecord] = {}
    cells: list[Cell] = []
    for variant in args.variants:
        first = STAGE1_OF[variant]
        if (first, 1) not in stages:
            stages[(first, 1)] = train_stage(args, variant, 1)
        stages[(variant, 2)] = train_stage(args, variant, 2)
        for task in args.tasks:
            evaluate(args, task, variant, stages[(variant, 2)].checkpoint)
            cells.append(cell(args, task, variant))
    if args.run_act:
        stages[("act", 2)] = train_act(args)
        for task in args.tasks:
            evaluate(args, task, "act", stages[("act", 2)].checkpoint, lerobot=True)
            cells.append(cell(args, task, "act"))
    markdown, rows = tables(args, stages, cells)
    write_text_atomic(args.work / "results.md", markdown)
    write_text_atomic(args.work / "results.csv", rows)
    if vae_s is not None:
        markdown += f"\nThe learned VAE (trained once, shared by every variant) took {vae_s / 60:.1f} min.\n"
    print("\n" + markdown, end="")
    print(f"written to {args.work / 'results.md'} and {args.work / 'results.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
