"""Stage markers shared by the multi-stage commands (`sogm demo`, `sogm run`): a finished stage leaves
OUT/.stages/NAME holding its duration, so that running the command again resumes at the first unfinished stage."""

from __future__ import annotations

import time
from pathlib import Path

from sogm.core.io import write_text


class Stages:
    def __init__(self, out: Path, tag: str, names: list[str] | tuple[str, ...]):
        self.dir, self.tag, self.names = out / ".stages", tag, list(names)

    def run(self, name: str, fn) -> None:
        """Run stage `name` (fn) unless its marker exists, printing its place among the stages and its time."""
        k = f"{self.names.index(name) + 1}/{len(self.names)}"
        if (self.dir / name).exists():
            print(f"[{self.tag}] {k} {name}: already done, skipping", flush=True)
            return
        t0 = time.perf_counter()
        print(f"[{self.tag}] {k} {name} ...", flush=True)
        fn()
        write_text(self.dir / name, f"{time.perf_counter() - t0:.1f} s\n")
        print(f"[{self.tag}] {k} {name}: done in {time.perf_counter() - t0:.1f} s", flush=True)

    def seconds(self) -> dict:
        """Stage -> its recorded duration, for the finished stages."""
        return {n: (self.dir / n).read_text().strip() for n in self.names if (self.dir / n).exists()}
