"""The app's data root and the only way a name from the browser becomes a path.

    DATA/recordings/<set>/*.mcap     episodes as recorded (one folder per recording set, usually per dataset)
    DATA/datasets/<name>/            LeRobot v3 datasets made by `vtam convert`
    DATA/runs/<name>/                training runs (`vtam train --out`), each with its job record and log

Every name that arrives from a page goes through `DataRoot.resolve`, which refuses anything that could leave
the root (`..`, separators, absolute paths, hidden names) with a message that says what is allowed.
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


def check_name(name: str, *, what: str = "name") -> str:
    """`name` itself if it is a plain folder name; otherwise a PathError that says what is allowed."""
    name = name.strip()
    if not NAME_RE.fullmatch(name) or ".." in name:
        raise PathError(
            f"{what} {name!r} is not allowed: use 1-64 letters, digits, '_', '-' or '.', starting with a letter "
            "or digit (no '/', no '..', no absolute paths)"
        )
    return name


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
        path = (self.area(area) / check_name(name, what=f"{area[:-1]} name")).resolve()
        if path.parent != self.area(area).resolve():  # e.g. a symlink planted inside the root
            raise PathError(f"{area[:-1]} {name!r} resolves outside {self.area(area)}")
        return path

    def names(self, area: Area) -> list[str]:
        """Existing folders of an area, sorted (hidden and odd names are skipped)."""
        folder = self.area(area)
        if not folder.is_dir():
            return []
        return sorted(p.name for p in folder.iterdir() if p.is_dir() and NAME_RE.fullmatch(p.name))

    def ensure(self) -> DataRoot:
        for area in AREAS:
            self.area(area).mkdir(parents=True, exist_ok=True)
        return self
