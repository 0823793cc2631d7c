"""The app's data root and the only way a name from the browser becomes a path.

    DATA/recordings/<set>/*.mcap     episodes as recorded (one folder per recording set, usually per dataset)
    DATA/datasets/<name>/            LeRobot v3 datasets made by `vtam convert`
    DATA/runs/<name>/                training runs (`vtam train --out`), each with its job record and log

Every name that arrives from a page goes through `DataRoot.resolve`, which refuses anything that could leave
the root (`..`, separators, absolute paths, hidden names, NUL bytes, a symlink planted in the root that leads
out of it) with a message that names the value and says what is allowed. A file chosen inside one of those
folders (a recording, a checkpoint) is checked with `DataRoot.inside` before it is read.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Area = Literal["recordings", "datasets", "runs"]
AREAS: tuple[Area, ...] = ("recordings", "datasets", "runs")
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class PathError(ValueError):
    """A name from the user that is not a plain folder name inside the data root."""


def check_name(name: object, *, what: str = "name") -> str:
    """`name` itself (stripped) if it is a plain folder name; otherwise a PathError that says what is allowed."""
    if not isinstance(name, str):
        raise PathError(f"{what} must be text, not {type(name).__name__} {shown(name)}")
    stripped = name.strip()
    if not NAME_RE.fullmatch(stripped) or ".." in stripped:
        raise PathError(
            f"{what} {shown(name)} is not allowed: use 1-64 letters, digits, '_', '-' or '.', starting with a "
            "letter or digit (no '/', no '..', no absolute paths)"
        )
    return stripped


def shown(value: object, limit: int = 80) -> str:
    """`value` as a message quotes it: repr (NUL bytes and newlines visible), shortened when very long."""
    text = repr(value)
    if len(text) <= limit:
        return text
    length = f" ({len(value)} characters)" if isinstance(value, str) else ""
    return f"{text[: limit - 3]}...{length}"


@dataclass(frozen=True)
class DataRoot:
    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root).expanduser().resolve())

    def area(self, area: Area) -> Path:
        if area not in AREAS:
            raise PathError(f"unknown area {area!r}; the areas are {', '.join(AREAS)}")
        return self.root / area

    def resolve(self, area: Area, name: str) -> Path:
        """DATA/<area>/<name>, refusing names that could escape the root (the folder need not exist)."""
        checked = check_name(name, what=f"{area[:-1]} name")
        base = self.area(area)
        real_base = base.resolve()
        if not real_base.is_relative_to(self.root):  # DATA/<area> itself a symlink to elsewhere
            raise PathError(
                f"{base} leads outside the data root (to {real_base}): point --data at the folder that holds "
                f"the data instead of linking {area} in"
            )
        path = (base / checked).resolve()
        if path.parent != real_base:  # e.g. a symlink planted inside the root
            raise PathError(f"{area[:-1]} {shown(name)} resolves outside {base} (to {path}): choose another")
        return path

    def inside(self, path: Path, *, what: str) -> Path:
        """`path` if it (after following symlinks) lies inside the data root; otherwise a PathError that
        starts with `what` (e.g. "recording 'x.mcap'")."""
        real = path.resolve()
        if not real.is_relative_to(self.root):
            raise PathError(f"{what} leads outside the data root (to {real}): it is not used")
        return path

    def names(self, area: Area) -> list[str]:
        """Existing folders of an area, sorted (hidden and odd names, and links out of it, are skipped)."""
        folder = self.area(area)
        if not folder.is_dir():
            return []
        real = folder.resolve()
        return sorted(
            p.name
            for p in folder.iterdir()
            if p.is_dir() and NAME_RE.fullmatch(p.name) and ".." not in p.name and p.resolve().parent == real
        )

    def ensure(self) -> DataRoot:
        for area in AREAS:
            self.area(area).mkdir(parents=True, exist_ok=True)
        return self
