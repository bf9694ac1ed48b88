"""zenoh at the edges: sessions from config, typed publish/subscribe, queries and queryables.

Everything that touches zenoh goes through here, so services hold pure logic and call
these helpers. Payloads are always schemas from ``messages`` (encoded by ``codec``).

Configuration (later sources override earlier ones):

1. defaults: peer mode, multicast scouting on (works on loopback);
2. a zenoh JSON5 config file named by ``POMONA_ZENOH_CONFIG`` (or ``TransportConfig.config_file``),
   which is where TLS and user/password settings go (see docs/DEPLOY.md);
3. environment: ``POMONA_ZENOH_MODE`` (peer|client|router), ``POMONA_ZENOH_CONNECT`` and
   ``POMONA_ZENOH_LISTEN`` (comma-separated endpoints such as ``tcp/127.0.0.1:7447``),
   ``POMONA_ZENOH_MULTICAST`` (0|1).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Generic, TypeVar

import zenoh

from .codec import Message, MessageError, decode, peek_schema
from .messages import ErrorReply

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

MODES = ("peer", "client", "router")


class TransportError(RuntimeError):
    """A query failed: no reply in time, or an error reply; ``key`` says which query."""

    def __init__(self, key: str, message: str, *, code: str = "unavailable") -> None:
        self.key = key
        self.code = code
        super().__init__(f"{key}: {message}")


class QueryTimeout(TransportError):
    def __init__(self, key: str, timeout_s: float) -> None:
        super().__init__(key, f"no reply within {timeout_s:.3g} s", code="timeout")


class RemoteError(TransportError):
    """The service answered with an :class:`ErrorReply`."""

    def __init__(self, key: str, reply: ErrorReply) -> None:
        self.reply = reply
        super().__init__(key, f"{reply.code}: {reply.message}", code=reply.code)


class ServiceError(Exception):
    """Raise from a queryable handler to answer with an ErrorReply of ``code``."""

    def __init__(self, message: str, code: str = "bad_request") -> None:
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class TransportConfig:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = True
    config_file: str | None = None
    timestamping: bool = True
    extra_json5: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None, base: TransportConfig | None = None) -> TransportConfig:
        env = dict(os.environ if env is None else env)
        cfg = base or cls()

        def endpoints(name: str) -> tuple[str, ...] | None:
            raw = env.get(name)
            if raw is None:
                return None
            return tuple(e.strip() for e in raw.split(",") if e.strip())

        updates: dict[str, Any] = {}
        if "POMONA_ZENOH_MODE" in env:
            updates["mode"] = env["POMONA_ZENOH_MODE"].strip()
        if (c := endpoints("POMONA_ZENOH_CONNECT")) is not None:
            updates["connect"] = c
        if (li := endpoints("POMONA_ZENOH_LISTEN")) is not None:
            updates["listen"] = li
        if "POMONA_ZENOH_MULTICAST" in env:
            flag = env["POMONA_ZENOH_MULTICAST"].strip().lower()
            if flag not in ("0", "1", "true", "false"):
                raise ValueError(f"POMONA_ZENOH_MULTICAST must be 0 or 1, got {flag!r}")
            updates["multicast_scouting"] = flag in ("1", "true")
        if "POMONA_ZENOH_CONFIG" in env:
            updates["config_file"] = env["POMONA_ZENOH_CONFIG"]
        return replace(cfg, **updates)

    def to_zenoh(self) -> zenoh.Config:
        if self.config_file:
            if not os.path.isfile(self.config_file):
                raise FileNotFoundError(f"zenoh config file {self.config_file!r} does not exist")
            conf = zenoh.Config.from_file(self.config_file)
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.timestamping:
            conf.insert_json5("timestamping/enabled", "true")
        for key, value in self.extra_json5.items():
            conf.insert_json5(key, json.dumps(value))
        return conf


def open_session(cfg: TransportConfig | None = None) -> zenoh.Session:
    """Open a zenoh session from ``cfg`` (default: ``TransportConfig.from_env()``)."""
    cfg = TransportConfig.from_env() if cfg is None else cfg
    return zenoh.open(cfg.to_zenoh())


# --------------------------------------------------------------------------- publish / subscribe

class TypedPublisher(Generic[M]):
    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M], *, compress_images: bool = False,
                 express: bool = False) -> None:
        self.key = key
        self.msg_type = msg_type
        self.compress_images = compress_images
        self._pub = session.declare_publisher(key, express=express)

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, got {type(msg).__name__}")
        self._pub.put(msg.encode(compress_images=self.compress_images))

    def undeclare(self) -> None:
        self._pub.undeclare()


class Latest(Generic[M]):
    """Keeps only the newest decoded sample of a key (a ring of one), with its arrival time."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M]) -> None:
        self.key = key
        self.msg_type = msg_type
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._value: M | None = None
        self._received_monotonic = 0.0
        self._count = 0
        self.decode_errors = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.msg_type)
        except MessageError:
            with self._lock:
                self.decode_errors += 1
            return
        with self._cond:
            self._value = msg
            self._received_monotonic = time.monotonic()
            self._count += 1
            self._cond.notify_all()

    @property
    def count(self) -> int:
        with self._lock:
            return self._count

    def get(self) -> M | None:
        with self._lock:
            return self._value

    def age_s(self) -> float:
        """Seconds since the last sample arrived (inf if none yet)."""
        with self._lock:
            return float("inf") if self._count == 0 else time.monotonic() - self._received_monotonic

    def wait(self, timeout_s: float, newer_than: int = 0) -> M:
        """Block until more than ``newer_than`` samples have arrived; returns the newest."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._count <= newer_than:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise QueryTimeout(self.key, timeout_s)
                self._cond.wait(left)
            assert self._value is not None
            return self._value

    def undeclare(self) -> None:
        self._sub.undeclare()


def subscribe(session: zenoh.Session, key: str, msg_type: type[M], callback: Callable[[M], None],
              on_error: Callable[[MessageError], None] | None = None) -> zenoh.Subscriber:
    """Call ``callback`` with every decoded sample; undecodable ones go to ``on_error``."""

    def _cb(sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), msg_type)
        except MessageError as exc:
            if on_error is not None:
                on_error(exc)
            return
        callback(msg)

    return session.declare_subscriber(key, _cb)


# --------------------------------------------------------------------------- queries

def query(session: zenoh.Session, key: str, request: Message, reply_type: type[R], timeout_s: float) -> R:
    """Send ``request`` to the queryable at ``key`` and return its decoded reply.

    Raises :class:`QueryTimeout` when nobody answers in time, :class:`RemoteError` when
    the service answers with an ErrorReply, and ``MessageError`` for a malformed reply.
    """
    replies = session.get(key, payload=request.encode(), timeout=timeout_s)
    for reply in replies:
        if reply.ok is None:
            raw = reply.err.payload.to_bytes() if reply.err is not None else b""
            try:
                raise RemoteError(key, decode(raw, ErrorReply))
            except MessageError:
                raise TransportError(key, f"error reply: {raw[:200]!r}") from None
        payload = reply.ok.payload.to_bytes()
        if peek_schema(payload) == ErrorReply.SCHEMA:
            raise RemoteError(key, decode(payload, ErrorReply))
        return decode(payload, reply_type)
    raise QueryTimeout(key, timeout_s)


def serve(session: zenoh.Session, key: str, request_type: type[M], handler: Callable[[M], Message],
          *, complete: bool = True) -> zenoh.Queryable:
    """Declare a queryable that decodes ``request_type``, calls ``handler`` and replies.

    A request that does not decode, or a :class:`ServiceError` from the handler, is
    answered with an :class:`ErrorReply` (as a normal reply, so clients get the reason);
    the queryable keeps serving either way. Other exceptions are bugs and propagate.
    """

    def _cb(q: zenoh.Query) -> None:
        raw = q.payload.to_bytes() if q.payload is not None else b""
        try:
            req = decode(raw, request_type)
        except MessageError as exc:
            q.reply(key, ErrorReply("bad_request", str(exc), request_type.SCHEMA).encode())
            return
        try:
            rep = handler(req)
        except ServiceError as exc:
            q.reply(key, ErrorReply(exc.code, str(exc), request_type.SCHEMA).encode())
            return
        q.reply(key, rep.encode())

    return session.declare_queryable(key, _cb, complete=complete)
