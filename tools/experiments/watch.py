"""Watching a run: the live viewer, the saved Rerun recording and the bag of its frames.

:class:`Watch` holds what the user asked for (``--viewer``, ``--viewer-save``, ``--record``);
:func:`watch_observers` opens the step observers for one run and closes them after it. A sweep
passes the same :class:`Watch` to every start (:mod:`.sweep`, in child processes), each start
with its own files (:meth:`Watch.for_start`: ``run_seed7.rrd``, ``DIR/seed_7``) and, live, its
own recording in the one viewer (Rerun's spawn reuses a viewer already listening).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from depthservo.controllers.loop import StepObserver
from depthservo.hal.config import RigConfig

if TYPE_CHECKING:
    from depthservo.tools.recording import Format


@dataclass(frozen=True)
class Watch:
    """What to watch of a run: live viewer, a saved .rrd, a recording of frames and commands."""

    viewer: bool = False
    viewer_save: Path | None = None
    viewer_every: int = 1
    record: Path | None = None
    record_format: Format = "mcap"

    @property
    def any(self) -> bool:
        return self.viewer or self.viewer_save is not None or self.record is not None

    def check_paths(self) -> None:
        """Fail before a long run, with the option named, when a file it asks for cannot be written
        (the folders that will hold the .rrd and the recording must be writable)."""
        from depthservo.tools.experiments.base import check_output_folder

        if self.viewer_save is not None:
            check_output_folder(self.viewer_save.parent, "--viewer-save")
        if self.record is not None:
            check_output_folder(self.record.parent, "--record")

    def for_start(self, seed: int) -> Watch:
        """The same watch with the files of one sweep start (suffix ``_seed<N>`` / ``seed_<N>``)."""
        save = self.viewer_save
        if save is not None:
            save = save.with_name(f"{save.stem}_seed{seed}{save.suffix or '.rrd'}")
        record = self.record / f"seed_{seed}" if self.record is not None else None
        return replace(self, viewer_save=save, record=record)


@contextmanager
def watch_observers(watch: Watch, experiment: Any, config: RigConfig) -> Iterator[list[StepObserver]]:
    """The observers ``watch`` asks for, flushed and closed after the block (also on errors)."""
    observers: list[StepObserver] = []
    closers: list[Callable[[], None]] = []
    try:
        if watch.viewer or watch.viewer_save is not None:
            from depthservo.tools.viewer import open_viewer

            view, close = open_viewer(
                f"depthservo/{config.name}", spawn=watch.viewer, save=watch.viewer_save,
                reference=lambda: getattr(experiment, "reference", None), every=watch.viewer_every,
            )
            observers.append(view)
            closers.append(close)
        if watch.record is not None:
            from depthservo.tools.recording import RecordingObserver, open_recording

            recorder = RecordingObserver(open_recording(watch.record, watch.record_format))
            observers.append(recorder)
            closers.append(recorder.close)
        yield observers
    finally:
        for close in reversed(closers):
            close()
