"""Pending capture queries: which frame answers which query (pure logic, no zenoh).

A capture asks for a frame *captured after the query arrived* (and after its
``not_before_ns``). The camera loop offers every new frame; a capture is answered by the
first frame whose stamp is strictly later than its threshold, or expires at its deadline.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Generic, TypeVar

from pomona.common.messages import CaptureRequest, RgbdFrame

T = TypeVar("T")

MAX_CAPTURE_TIMEOUT_S = 60.0


class CaptureRequestError(ValueError):
    pass


@dataclass
class PendingCapture(Generic[T]):
    token: T  # the zenoh query (or anything the caller answers with)
    after_ns: int  # answer with a frame whose stamp_ns > after_ns
    deadline_ns: int
    compress: bool


def check_request(req: CaptureRequest) -> None:
    if not 0.0 < req.timeout_s <= MAX_CAPTURE_TIMEOUT_S:
        raise CaptureRequestError(f"timeout_s must be in (0, {MAX_CAPTURE_TIMEOUT_S:g}] s, got {req.timeout_s}")
    if req.not_before_ns < 0:
        raise CaptureRequestError(f"not_before_ns must be >= 0 (ns since the Unix epoch), got {req.not_before_ns}")


class CaptureBook(Generic[T]):
    """Thread-safe list of pending captures."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[PendingCapture[T]] = []

    def add(self, token: T, req: CaptureRequest, arrival_ns: int) -> PendingCapture[T]:
        check_request(req)
        p = PendingCapture(token, max(arrival_ns, req.not_before_ns), arrival_ns + int(req.timeout_s * 1e9),
                           req.compress)
        with self._lock:
            self._pending.append(p)
        return p

    def __len__(self) -> int:
        with self._lock:
            return len(self._pending)

    def take_answered(self, frame: RgbdFrame) -> list[PendingCapture[T]]:
        """Remove and return the captures that ``frame`` answers."""
        with self._lock:
            done = [p for p in self._pending if frame.stamp_ns > p.after_ns]
            self._pending = [p for p in self._pending if not frame.stamp_ns > p.after_ns]
        return done

    def take_expired(self, now_ns: int) -> list[PendingCapture[T]]:
        with self._lock:
            done = [p for p in self._pending if now_ns >= p.deadline_ns]
            self._pending = [p for p in self._pending if now_ns < p.deadline_ns]
        return done

    def take_all(self) -> list[PendingCapture[T]]:
        with self._lock:
            done, self._pending = self._pending, []
        return done
