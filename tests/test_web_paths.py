"""Names from the web UI stay inside the data root (issue 8): every entry point the page's callbacks reach.

Each bad name (`..`, absolute paths, `a/../../b`, empty, NUL bytes, very long, hidden, and symlinks planted in
the data root that lead out of it) goes through the session objects the callbacks call (RecordSession,
Evaluation, TrainJobs, Curation). Each must be refused with a message that names it, and nothing may be created
or changed anywhere under the test's folder (the data root and its siblings).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest

import web.train
from collect.config import SimCameraConfig
from collect.eval.policy_process import PolicyError
from collect.recorder.recorder import RecorderSettings
from collect.session import wait_until_live
from web.curate import Curation
from web.evaluate import Evaluation
from web.paths import Area, DataRoot, PathError, check_name, shown
from web.record import NotAllowed, RecordSession, Setup, app_rig
from web.train import PATH_FLAGS, JobError, TrainJobs

BAD_NAMES = [
    "..",
    "../../etc",
    "/etc/passwd",
    "/tmp/x",
    "a/../../b",
    "a/b",
    "",
    "   ",
    ".",
    ".hidden",
    "a\x00b",
    "\x00",
    "x" * 300,
    "~",
    "a\\b",
    "a\nb",
]
REFUSED = (PathError, JobError, PolicyError, NotAllowed, ValueError)


@dataclass
class Tree:
    """A data root with something real in each area, and a folder beside it the symlinks lead into."""

    tmp: Path
    data: DataRoot
    outside: Path

    def snapshot(self) -> dict[str, tuple[int, int, bool]]:
        """Every path under the test's folder (the data root and its siblings): size, mtime, is a link."""
        found = {}
        for top, dirs, files in os.walk(self.tmp):
            for name in dirs + files:
                path = Path(top) / name
                st = path.lstat()
                found[str(path.relative_to(self.tmp))] = (st.st_size, st.st_mtime_ns, path.is_symlink())
        return found


def _checkpoint(folder: Path, stage: int) -> None:
    folder.mkdir(parents=True)
    (folder / "model.safetensors").write_bytes(b"weights")
    (folder / "config.json").write_text(json.dumps({"stage": stage, "step": 1}))
    (folder.parent / "latest").write_text(folder.name + "\n")


def _dataset(root: Path) -> None:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": 0, "fps": 30}))


@pytest.fixture
def tree(tmp_path: Path) -> Tree:
    data = DataRoot(tmp_path / "data").ensure()
    outside = tmp_path / "outside"
    (outside / "set").mkdir(parents=True)
    (outside / "set" / "secret.mcap").write_bytes(b"not for the app")
    (outside / "secret.mcap").write_bytes(b"not for the app")
    _dataset(outside / "dataset")
    _checkpoint(outside / "run1" / "checkpoints" / "step_000001", stage=1)
    _checkpoint(outside / "run2" / "checkpoints" / "step_000001", stage=2)
    (outside / "train.log").write_text("a secret line\n")
    # the real things inside the root
    (data.area("recordings") / "demos").mkdir()
    _dataset(data.area("datasets") / "sim")
    _checkpoint(data.area("runs") / "s1" / "checkpoints" / "step_000001", stage=1)
    _checkpoint(data.area("runs") / "s2" / "checkpoints" / "step_000001", stage=2)
    # symlinks planted inside the root, leading out of it
    (data.area("recordings") / "link").symlink_to(outside / "set")
    (data.area("recordings") / "demos" / "planted.mcap").symlink_to(outside / "secret.mcap")
    (data.area("datasets") / "link").symlink_to(outside / "dataset")
    (data.area("runs") / "link1").symlink_to(outside / "run1")
    (data.area("runs") / "link2").symlink_to(outside / "run2")
    (data.area("runs") / "s1" / "checkpoints" / "step_000009").symlink_to(
        outside / "run1" / "checkpoints" / "step_000001"
    )
    (data.area("runs") / "s2" / "checkpoints" / "step_000009").symlink_to(
        outside / "run2" / "checkpoints" / "step_000001"
    )
    (data.area("runs") / "s1" / "train.log").symlink_to(outside / "train.log")
    return Tree(tmp_path, data, outside)


def refused(value: object, call: Callable[..., object], *args: Any, **kwargs: Any) -> str:
    """`call(*args, **kwargs)` must raise one of the refusals, naming `value` (or the part of it refused)."""
    with pytest.raises(REFUSED) as caught:
        call(*args, **kwargs)
    message = str(caught.value)
    parts = [value, *(value.strip().split("/") if isinstance(value, str) else [])]
    assert any(shown(part) in message or repr(part) in message for part in parts), (value, message)
    return message


def test_check_name_refuses_each_bad_name_saying_what_is_allowed() -> None:
    for bad in BAD_NAMES:
        message = refused(bad, check_name, bad, what="recording set")
        assert message.startswith("recording set ") and "letters, digits" in message
    assert "(300 characters)" in refused("x" * 300, check_name, "x" * 300)
    assert "\\x00" in refused("a\x00b", check_name, "a\x00b")  # visible, not cut at the NUL
    refused(None, check_name, None)
    assert check_name("  demos ") == "demos" and check_name("run-1.b_2") == "run-1.b_2"


def test_the_data_root_refuses_bad_names_and_symlinks_out_of_it(tree: Tree) -> None:
    before = tree.snapshot()
    data = tree.data
    for area in ("recordings", "datasets", "runs"):
        for bad in [*BAD_NAMES, str(tree.outside / "made")]:
            refused(bad, data.resolve, area, bad)
    links: list[tuple[Area, str]] = [("recordings", "link"), ("datasets", "link"), ("runs", "link1")]
    for area, link in links:
        assert "resolves outside" in refused(link, data.resolve, area, link)
        assert link not in data.names(area)  # listed nowhere, so no view offers it
    assert data.names("runs") == ["s1", "s2"] and data.names("recordings") == ["demos"]
    assert data.resolve("runs", "s1") == data.root / "runs" / "s1"
    refused("../x", data.area, "../x")
    # a whole area linked out of the root
    other = DataRoot(tree.tmp / "data2")
    other.root.mkdir()
    (other.root / "recordings").symlink_to(tree.outside)
    with pytest.raises(PathError, match="leads outside the data root"):
        other.resolve("recordings", "set")
    assert {k: v for k, v in tree.snapshot().items() if not k.startswith("data2")} == before


# ---- the Record and Evaluate views ------------------------------------------------------------------------


@pytest.fixture
def session(tree: Tree) -> Iterator[RecordSession]:
    base = app_rig(seed=2)
    small = SimCameraConfig(width=160, height=120)
    rig = replace(base, devices={**base.devices, "front": small, "wrist": small})
    settings = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)
    with RecordSession(tree.data, rig, settings=settings, setup=Setup(countdown_s=0, operator="ada")) as s:
        wait_until_live(s.rig)
        s.claim("a")
        yield s


def test_the_record_view_refuses_recording_sets_outside_the_root(tree: Tree, session: RecordSession) -> None:
    before = tree.snapshot()
    for bad in [*BAD_NAMES, str(tree.outside / "made"), "link"]:
        refused(bad, session.configure, "a", recordings=bad)
        status = session.status()
        assert status.setup.recordings == "demos" and status.state == "idle"
    assert tree.snapshot() == before
    # an app started on a planted link refuses to start, rather than record out of the root
    with pytest.raises(PathError, match="'link' resolves outside"):
        RecordSession(tree.data, app_rig(), setup=Setup(recordings="link")).__enter__()
    assert tree.snapshot() == before


def test_the_evaluate_view_loads_checkpoints_from_inside_the_root_only(
    tree: Tree, session: RecordSession
) -> None:
    evaluation = Evaluation(session, TrainJobs(tree.data))
    try:
        before = tree.snapshot()
        # only the root's own stage-II checkpoint is offered: not the linked run's, not the planted step
        assert evaluation.checkpoints() == ["s2/step_000001"]
        names = [
            *BAD_NAMES,
            "s2/../link2",
            "s2/step_000001/../../link2",
            "link2/step_000001",
            "s2/step_000009",
        ]
        for bad in [*names, str(tree.outside / "run2" / "checkpoints" / "step_000001")]:
            refused(bad, evaluation.load, "a", checkpoint=bad)
            assert evaluation.status().policy == "none"
        message = refused("s2/step_000009", evaluation.load, "a", checkpoint="s2/step_000009")
        assert "leads outside the data root" in message
        # the device goes into the policy server's command line: one plain word
        for device in ("cpu --checkpoint /etc", "--checkpoint=/tmp/x", "cuda;rm", "cuda:0 x"):
            refused(device, evaluation.load, "a", checkpoint="s2/step_000001", device=device)
        assert evaluation.status().policy == "none"
        assert tree.snapshot() == before
    finally:
        evaluation.close()


# ---- the Train view ---------------------------------------------------------------------------------------


@pytest.fixture
def jobs(tree: Tree, monkeypatch: pytest.MonkeyPatch) -> TrainJobs:
    def no_process(*args: object, **kwargs: object) -> None:
        raise AssertionError("a process was started")

    monkeypatch.setattr(web.train.subprocess, "Popen", no_process)
    return TrainJobs(tree.data)


def test_path_flags_are_the_trainers_path_options() -> None:
    import dataclasses

    from train.config import TrainConfig

    paths = {
        "--" + f.name.replace("_", "-")
        for f in dataclasses.fields(TrainConfig)
        if "Path" in str(f.type)  # the annotations are strings (from __future__ import annotations)
    }
    assert paths == set(PATH_FLAGS) | {"--dataset", "--out", "--init"}


def test_the_train_view_refuses_names_and_options_that_leave_the_root(tree: Tree, jobs: TrainJobs) -> None:
    before = tree.snapshot()
    launch: dict[str, Any] = {"name": "new", "dataset": "sim", "preset": "tiny", "stage": 1, "steps": 5}
    outside = str(tree.outside / "made")
    for bad in [*BAD_NAMES, outside]:
        refused(bad, jobs.launch, **(launch | {"name": bad}))
        refused(bad, jobs.launch, **(launch | {"dataset": bad}))
        if bad.strip():  # an empty init is "none" (the stage-2 check says so)
            refused(bad, jobs.launch, **(launch | {"stage": 2, "init": bad}))
        for call in (jobs.job, jobs.progress, jobs.log_tail, jobs.checkpoints, jobs.cancel, jobs.curves):
            refused(bad, call, bad)
    # symlinks planted in the root: a dataset, a stage-1 run, one of its checkpoints
    assert "resolves outside" in refused("link", jobs.launch, **(launch | {"dataset": "link"}))
    assert "resolves outside" in refused("link1", jobs.launch, **(launch | {"stage": 2, "init": "link1"}))
    message = refused("s1/step_000009", jobs.launch, **(launch | {"stage": 2, "init": "s1/step_000009"}))
    assert "leads outside the data root" in message
    for init in ("s1/../link1", "s1/step_000001/../../../outside", "s1//step_000001"):
        refused(init, jobs.launch, **(launch | {"stage": 2, "init": init}))
    assert [j.name for j in jobs.jobs()] == [
        "s2",
        "s1",
    ]  # the linked runs are not listed (nor break the list)
    assert [c.name for c in jobs.checkpoints("s1")] == ["step_000001"]  # nor the planted checkpoint
    assert "secret" not in jobs.log_tail("s1") and "outside the data root" in jobs.log_tail("s1")
    # the extra options: nothing the job sets, and no file or folder outside the root, however spelt
    smuggled = [
        (["--out", outside], "--out is set by the job"),
        (["--out=" + outside], "--out is set by the job"),
        (["--dataset", str(tree.outside / "dataset")], "--dataset is set by the job"),
        (["--init", str(tree.outside / "run1")], "--init is set by the job"),
        (["--resume"], "--resume is set by the job"),
        (["--preset=paper"], "--preset is set by the job"),
        (["--cache-dir", outside], f"--cache-dir {outside!r} is outside the data root"),
        (["--cache_dir=" + outside], f"--cache-dir {outside!r} is outside the data root"),
        (["--vae-path", "/etc"], "--vae-path '/etc' is outside the data root"),
        (["--vae_path", "../outside"], "--vae-path '../outside' is outside the data root"),
        (["--text-encoder", "datasets/../../outside"], "--text-encoder 'datasets/../../outside' is outside"),
        (
            ["--deepspeed", "datasets/link/meta/info.json"],
            "--deepspeed 'datasets/link/meta/info.json' is out",
        ),
        (["--cache-dir", "a\x00b"], "--cache-dir 'a\\x00b' is not allowed"),
        (["--cache-dir"], "--cache-dir needs a file or folder inside the data root"),
        (["--optim.lr", "1e-4", "--cache-dir", "--out"], "--cache-dir needs a file or folder"),
        (["--optim.lr", "1e-4", "--no-resume", "--out"], "--out is set by the job"),
    ]
    for extra, needle in smuggled:
        with pytest.raises(JobError) as caught:
            jobs.launch(**(launch | {"extra_args": extra}))
        assert needle in str(caught.value), (extra, str(caught.value))
    assert tree.snapshot() == before
    # inside the root they are fine: made absolute, so the run folder as working directory changes nothing
    assert jobs._extra_args(["--cache-dir", "cache", "--vae_path=models/vae", "--optim.lr", "1e-4"]) == [
        f"--cache-dir={tree.data.root / 'cache'}",
        f"--vae-path={tree.data.root / 'models' / 'vae'}",
        "--optim.lr",
        "1e-4",
    ]


# ---- the Curate view --------------------------------------------------------------------------------------


def test_the_curate_view_refuses_sources_episodes_and_datasets_outside_the_root(tree: Tree) -> None:
    (tree.data.area("recordings") / "demos" / "ok.mcap").write_bytes(b"")  # a plain file beside the link
    before = tree.snapshot()
    with Curation(tree.data) as curation:
        assert [(s["kind"], s["name"]) for s in curation.sources()] == [
            ("recordings", "demos"),
            ("datasets", "sim"),
        ]
        for bad in [*BAD_NAMES, str(tree.outside / "made"), "link"]:
            for kind in ("recordings", "datasets"):
                refused(bad, curation.episodes, kind, bad)
                refused(bad, curation.stats, kind, bad)
                refused(bad, curation.relabel, kind, bad, 0, True)
                refused(bad, curation.delete, kind, bad, [0])
            refused(bad, curation.start_conversion, bad, ["ok.mcap"], "new")
            refused(bad, curation.start_conversion, "demos", ["ok.mcap"], bad)
        refused("../recordings", curation.episodes, "../recordings", "demos")
        # episode names: a file of the set, never a path, never a planted link
        refs = [*BAD_NAMES, "../link/secret.mcap", str(tree.outside / "secret.mcap"), "planted.mcap"]
        for ref in refs:
            refused(ref, curation.episode, "recordings", "demos", ref)
            refused(ref, curation.relabel, "recordings", "demos", ref, True)
            refused(ref, curation.annotate, "recordings", "demos", ref, notes="x")
            refused(ref, curation.delete, "recordings", "demos", [ref])
            refused(ref, curation.restore, "recordings", "demos", [ref])
            refused(ref, curation.thumbnail, "recordings", "demos", ref)
            refused(ref, curation.start_conversion, "demos", [ref], "new")
        message = refused("planted.mcap", curation.episode, "recordings", "demos", "planted.mcap")
        assert "leads outside the data root" in message
        # by position in the listing too (ok.mcap, planted.mcap)
        message = refused("planted.mcap", curation.relabel, "recordings", "demos", 1, True)
        assert "leads outside the data root" in message
        assert curation.conversions() == []
    assert tree.snapshot() == before
