"""What every image source offers: `read()` the next Frame (None when there is none: end of a
replay, or a live stream that delivered nothing within the timeout), iteration, and `close()`."""
from __future__ import annotations

from typing import Iterator, Optional, Protocol, runtime_checkable

from needle.types import Frame


@runtime_checkable
class ImageSource(Protocol):
    source_id: str

    def read(self) -> Optional[Frame]: ...

    def close(self) -> None: ...


class SourceBase:
    """Iteration and context management on top of `read()`."""

    source_id = ""

    def read(self) -> Optional[Frame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __iter__(self) -> Iterator[Frame]:
        while True:
            frame = self.read()
            if frame is None:
                return
            yield frame

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
