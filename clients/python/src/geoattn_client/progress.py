"""Progress of one long request, as far as the transport can honestly tell.

The server reports no progress of its own (neither the HTTP API nor gRPC `Predict` streams any), so what
a client can know is bytes: how much of the cloud has been written to the socket, that the server now
has it all and is working, and how much of the answer has arrived. Over HTTP all three are measured;
a gRPC message is handed to the library whole, so there the upload is reported once, before the call,
and the download once, when the answer is in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

Phase = Literal["upload", "processing", "download"]


@dataclass(frozen=True)
class Progress:
    """phase:  upload (sending the cloud), processing (all sent, waiting for the server), download.
    done:   bytes of this phase so far (0 while processing).
    total:  bytes this phase will take, when known."""

    phase: Phase
    done: int
    total: int | None

    @property
    def fraction(self) -> float | None:
        """Share of the phase done, in [0, 1]; None when the total is unknown."""
        if not self.total:
            return None
        return min(1.0, self.done / self.total)


ProgressCallback = Callable[[Progress], None]


def report(callback: ProgressCallback | None, phase: Phase, done: int, total: int | None) -> None:
    if callback is not None:
        callback(Progress(phase, done, total))
