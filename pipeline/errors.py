"""Errors that name what was wrong and what to do, so a failed scene explains itself."""

from __future__ import annotations

from pathlib import Path

DISK_FULL_FIX = "Free space on its disk (or use a folder on another) and run the command again: nothing it wrote before is lost."


class InputError(ValueError):
    """Bad user input (a file, a parameter): names the input, the problem and the fix."""

    def __init__(self, what: str | Path, problem: str, fix: str):
        self.what, self.problem, self.fix = str(what), problem, fix
        super().__init__(f"{what}: {problem}. {fix}")

    def __reduce__(self):  # picklable across processes (Dask workers, Prefect results)
        return type(self), (self.what, self.problem, self.fix)


class StageFailed(RuntimeError):
    """A scene failed a pipeline stage (e.g. SfM below its quality gate); the scene is failed, not the build."""

    def __init__(self, stage: str, reason: str):
        self.stage, self.reason = stage, reason
        super().__init__(f"stage {stage!r} failed: {reason}")

    def __reduce__(self):
        return type(self), (self.stage, self.reason)
