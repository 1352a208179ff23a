"""The items of a run as workers take them: the manifest's, streamed, and first those whose worker was lost."""

from __future__ import annotations

from collections import deque
from typing import Iterator, Optional

from .worker import lost_record

__all__ = ["WorkQueue", "ATTEMPTS"]

ATTEMPTS = 3  # tries of an item whose worker is lost (a process killed, an actor or a node gone) in one run


class WorkQueue:
    """Items handed to workers one at a time; an item whose worker was lost goes back to the front, until it
    has been tried :data:`ATTEMPTS` times.

    Args:
        items: the items to process, read as workers take them.
        count: how many ``items`` holds (for pool sizes and the ETA).
    """

    def __init__(self, items: Iterator[dict], count: int) -> None:
        self._items, self._left = iter(items), count
        self._again: deque[dict] = deque()
        self._tries: dict[str, int] = {}
        self.retried = 0  # items handed out again after their worker was lost

    @property
    def remaining(self) -> int:
        """Items not handed out yet, those to try again included."""
        return self._left + len(self._again)

    def take(self) -> Optional[dict]:
        """The next item, or None when there is none."""
        if self._again:
            return self._again.popleft()
        item = next(self._items, None) if self._left > 0 else None
        self._left = self._left - 1 if item is not None else 0
        return item

    def give_back(self, item: dict) -> None:
        """``item`` could not be handed to its worker: it goes back to the front, not counted as a try."""
        self._again.appendleft(item)

    def lost(self, item: dict, why: str) -> Optional[dict]:
        """``item``'s worker was lost: it goes back to the front (None), or after its last try, its lost record."""
        tries = self._tries[item["key"]] = self._tries.get(item["key"], 1) + 1
        if tries > ATTEMPTS:
            return lost_record(item, f"{why} (tried {ATTEMPTS} times)")
        self.retried += 1
        self._again.append(item)
        return None
