"""zenoh at the edges: sessions from config, typed publish/subscribe, queries and queryables.

Everything that touches zenoh goes through here, so services hold pure logic and call
these helpers. Payloads are always schemas from ``messages`` (encoded by ``codec``).

Configuration (later sources override earlier ones):

1. defaults: peer mode, multicast scouting on (works on loopback), timestamping on;
2. a zenoh JSON5 config file named by ``POMONA_ZENOH_CONFIG`` (or ``TransportConfig.config_file``,
   or ``--config`` of every service); anything zenoh knows (TLS, user/password, access control,
   shared memory) can be set there (see docs/DEPLOY.md);
3. environment variables, which override the file:

   ==============================  ==============================================================
   ``POMONA_ZENOH_MODE``           ``peer`` | ``client`` | ``router``
   ``POMONA_ZENOH_CONNECT``        comma-separated endpoints, e.g. ``tcp/127.0.0.1:7447``
   ``POMONA_ZENOH_LISTEN``         comma-separated endpoints to listen on
   ``POMONA_ZENOH_MULTICAST``      ``0`` | ``1``: multicast scouting
   ``POMONA_ZENOH_CONFIG``         path of a zenoh JSON5 config file
   ``POMONA_ZENOH_TLS_ROOT_CA``    PEM file of the CA that signed the peer's/router's certificate
   ``POMONA_ZENOH_TLS_CERT``       PEM certificate of this process (listening side, and mTLS)
   ``POMONA_ZENOH_TLS_KEY``        PEM private key matching ``POMONA_ZENOH_TLS_CERT``
   ``POMONA_ZENOH_TLS_MTLS``       ``0`` | ``1``: require and present client certificates
   ``POMONA_ZENOH_USER``           user name for zenoh's user/password authentication
   ``POMONA_ZENOH_PASSWORD``       its password (prefer ``POMONA_ZENOH_PASSWORD_FILE``)
   ``POMONA_ZENOH_PASSWORD_FILE``  file whose first line is the password (docker secrets)
   ``POMONA_ZENOH_USERS_FILE``     ``user:password`` lines a router/listener accepts
   ==============================  ==============================================================

   TLS endpoints are written ``tls/<host>:<port>``; the TLS settings map to zenoh's
   ``transport/link/tls/*`` and the user settings to ``transport/auth/usrpwd/*``.

Callbacks run on zenoh's threads and must not block. A queryable whose handler takes
seconds (the arm's execute replies when the trajectory is done) uses
``serve(..., threaded=True)`` (:class:`WorkerQueryable`): the callback only queues the
:class:`zenoh.Query`; a worker thread decodes, handles, replies and then drops the query,
which sends zenoh's final response (the querier waits for it, so a query must be dropped
exactly once after its replies).

Liveliness: :func:`declare_token` at ``ks.health(service)`` says a service is up;
:class:`LivenessWatcher` tracks who is up and waits for a set of services.
Late joiners: :class:`LatchedPublisher` publishes and also answers a queryable on the same
key with its last value; :func:`fetch_latest` (or ``Latest(..., initial_timeout_s=...)``) reads it.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Generic, Literal, TypeVar, overload

import zenoh

from .codec import Message, MessageError, decode, peek_schema
from .keys import KeySpace
from .messages import ErrorReply

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

MODES = ("peer", "client", "router")

log = logging.getLogger(__name__)


class TransportError(RuntimeError):
    """A query failed: no reply in time, or an error reply; ``key`` says which query."""

    def __init__(self, key: str, message: str, *, code: str = "unavailable") -> None:
        self.key = key
        self.code = code
        super().__init__(f"{key}: {message}")


class QueryTimeout(TransportError):  # noqa: N818 (public name)
    def __init__(self, key: str, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        super().__init__(key, f"no reply within {timeout_s:.3g} s", code="timeout")


class RemoteError(TransportError):
    """The service answered with an :class:`ErrorReply`."""

    def __init__(self, key: str, reply: ErrorReply) -> None:
        self.reply = reply
        super().__init__(key, f"{reply.code}: {reply.message}", code=reply.code)


class ServicesMissing(TransportError):  # noqa: N818 (reads like QueryTimeout)
    """:meth:`LivenessWatcher.wait_for` timed out; ``missing`` names the services not up."""

    def __init__(self, key: str, missing: Iterable[str], timeout_s: float) -> None:
        self.missing = tuple(sorted(missing))
        self.timeout_s = timeout_s
        super().__init__(key, f"services not up after {timeout_s:.3g} s: {', '.join(self.missing)}",
                         code="timeout")


class ServiceError(Exception):
    """Raise from a queryable handler to answer with an ErrorReply of ``code``."""

    def __init__(self, message: str, code: str = "bad_request") -> None:
        self.code = code
        super().__init__(message)


# --------------------------------------------------------------------------- configuration

def _flag(env: dict[str, str], name: str) -> bool | None:
    if name not in env:
        return None
    flag = env[name].strip().lower()
    if flag not in ("0", "1", "true", "false"):
        raise ValueError(f"{name} must be 0 or 1, got {flag!r}")
    return flag in ("1", "true")


def _existing_file(setting: str, path: str | None) -> None:
    if path is not None and not os.path.isfile(path):
        raise FileNotFoundError(f"{setting}: file {path!r} does not exist")


@dataclass(frozen=True)
class TransportConfig:
    """How to open a zenoh session. Build with ``TransportConfig.from_env()`` (see the module doc)."""

    # ``None`` leaves the setting to the config file, or to zenoh's default (peer mode,
    # multicast scouting on) when there is no file: a locked-down file is never overridden.
    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool | None = None
    config_file: str | None = None
    timestamping: bool = True
    extra_json5: dict[str, Any] = field(default_factory=dict)
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_mtls: bool = False
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    users_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        for name in ("connect", "listen"):
            for ep in getattr(self, name):
                if "/" not in ep:
                    raise ValueError(f"{name} endpoint must look like 'tcp/127.0.0.1:7447', got {ep!r}")
        if (self.user is None) != (self.password is None):
            raise ValueError("zenoh user and password must be given together")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key must be given together")
        if self.tls_mtls and self.tls_cert is None:
            raise ValueError("tls_mtls needs tls_cert and tls_key")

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
        if (mc := _flag(env, "POMONA_ZENOH_MULTICAST")) is not None:
            updates["multicast_scouting"] = mc
        if (mt := _flag(env, "POMONA_ZENOH_TLS_MTLS")) is not None:
            updates["tls_mtls"] = mt
        for var, name in (("POMONA_ZENOH_CONFIG", "config_file"), ("POMONA_ZENOH_TLS_ROOT_CA", "tls_root_ca"),
                          ("POMONA_ZENOH_TLS_CERT", "tls_cert"), ("POMONA_ZENOH_TLS_KEY", "tls_key"),
                          ("POMONA_ZENOH_USER", "user"), ("POMONA_ZENOH_PASSWORD", "password"),
                          ("POMONA_ZENOH_USERS_FILE", "users_file")):
            if env.get(var):
                updates[name] = env[var]
        if env.get("POMONA_ZENOH_PASSWORD_FILE"):
            path = env["POMONA_ZENOH_PASSWORD_FILE"]
            _existing_file("POMONA_ZENOH_PASSWORD_FILE", path)
            with open(path, encoding="utf-8") as fh:
                updates["password"] = fh.readline().rstrip("\r\n")
        return replace(cfg, **updates)

    def to_zenoh(self) -> zenoh.Config:
        _existing_file("zenoh config file", self.config_file)
        _existing_file("tls_root_ca", self.tls_root_ca)
        _existing_file("tls_cert", self.tls_cert)
        _existing_file("tls_key", self.tls_key)
        _existing_file("users_file", self.users_file)
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()

        def put(key: str, value: Any) -> None:
            conf.insert_json5(key, json.dumps(value))

        if self.mode is not None:
            put("mode", self.mode)
        if self.connect:
            put("connect/endpoints", list(self.connect))
        if self.listen:
            put("listen/endpoints", list(self.listen))
        if self.multicast_scouting is not None:
            put("scouting/multicast/enabled", self.multicast_scouting)
        if self.timestamping:
            put("timestamping/enabled", True)
        tls = "transport/link/tls/"
        if self.tls_root_ca:
            put(tls + "root_ca_certificate", self.tls_root_ca)
        if self.tls_cert and self.tls_key:
            put(tls + "listen_certificate", self.tls_cert)
            put(tls + "listen_private_key", self.tls_key)
            if self.tls_mtls:
                put(tls + "connect_certificate", self.tls_cert)
                put(tls + "connect_private_key", self.tls_key)
        if self.tls_mtls:
            put(tls + "enable_mtls", True)
        if self.user is not None:
            put("transport/auth/usrpwd/user", self.user)
            put("transport/auth/usrpwd/password", self.password)
        if self.users_file:
            put("transport/auth/usrpwd/dictionary_file", self.users_file)
        for key, value in self.extra_json5.items():
            put(key, value)
        return conf


def open_session(cfg: TransportConfig | None = None) -> zenoh.Session:
    """Open a zenoh session from ``cfg`` (default: ``TransportConfig.from_env()``)."""
    cfg = TransportConfig.from_env() if cfg is None else cfg
    return zenoh.open(cfg.to_zenoh())


# --------------------------------------------------------------------------- publish / subscribe

def congestion_control_for(msg_type: type[Message]) -> zenoh.CongestionControl:
    """DROP for a stream message (``DROP_WHEN_CONGESTED``: only the newest sample matters),
    BLOCK for an event, so that a burst of camera frames on the same link never costs an FSM
    transition or an attempt record (zenoh's default, DROP, lets a put be discarded once the
    transmit queue stays full for about a millisecond)."""
    return zenoh.CongestionControl.DROP if msg_type.DROP_WHEN_CONGESTED else zenoh.CongestionControl.BLOCK


_PRIORITY_OF_TRAFFIC = {
    "control": zenoh.Priority.INTERACTIVE_HIGH,
    "normal": zenoh.Priority.DATA,  # zenoh's default
    "bulk": zenoh.Priority.DATA_LOW,
}


def priority_for(msg_type: type[Message]) -> zenoh.Priority:
    """zenoh priority of a message type's traffic class (``Message.TRAFFIC``).

    Each priority has its own transmit queue, and a queue is sent only when the more urgent ones are
    empty. So a heartbeat or a stop ("control") overtakes camera frames ("bulk") that are already
    queued on a congested link, where before it waited behind them. Messages of one class keep their
    order; the classes do not keep order with each other. A query travels in its request's class,
    and zenoh sends its replies at the query's priority (it ignores a priority given to a reply)."""
    return _PRIORITY_OF_TRAFFIC[msg_type.TRAFFIC]


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key; the congestion control and the priority follow the
    type (:func:`congestion_control_for`, :func:`priority_for`)."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M], *, compress_images: bool = False,
                 express: bool = False) -> None:
        self.key = key
        self.msg_type = msg_type
        self.compress_images = compress_images
        self._pub = session.declare_publisher(key, express=express, priority=priority_for(msg_type),
                                              congestion_control=congestion_control_for(msg_type))

    def _check(self, msg: M) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, got {type(msg).__name__}")

    def put(self, msg: M) -> None:
        self._check(msg)
        self._pub.put(msg.encode(compress_images=self.compress_images))

    def matched(self) -> bool:
        """Whether a subscriber on this key is known to the session now (zenoh's matching status:
        a message put before the subscriber's declaration has reached this session is not delivered)."""
        # (zenoh's stubs type matching_status as bool; at run time it is a MatchingStatus)
        return bool(self._pub.matching_status.matching)  # type: ignore[attr-defined]

    def undeclare(self) -> None:
        self._pub.undeclare()


class LatchedPublisher(TypedPublisher[M]):
    """A publisher that also answers queries on its key with the last value put (for late joiners).

    Use it for state that a newcomer needs at once (the FSM state, a scene summary); read it
    with :func:`fetch_latest` or ``Latest(..., initial_timeout_s=...)``. Before the first
    ``put`` a query gets no reply.
    """

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M], *, compress_images: bool = False,
                 express: bool = False) -> None:
        super().__init__(session, key, msg_type, compress_images=compress_images, express=express)
        self._lock = threading.Lock()
        self._last: M | None = None
        self._last_bytes: bytes | None = None
        self._queryable = session.declare_queryable(key, self._on_query, complete=True)

    def _on_query(self, q: zenoh.Query) -> None:
        with self._lock:
            payload = self._last_bytes
        with q:
            if payload is not None:
                q.reply(self.key, payload)

    @property
    def last(self) -> M | None:
        with self._lock:
            return self._last

    def put(self, msg: M) -> None:
        self._check(msg)
        payload = msg.encode(compress_images=self.compress_images)
        with self._lock:
            self._last, self._last_bytes = msg, payload
        self._pub.put(payload)

    def undeclare(self) -> None:
        self._queryable.undeclare()
        super().undeclare()


def fetch_latest(session: zenoh.Session, key: str, msg_type: type[M], timeout_s: float) -> M | None:
    """The last value a :class:`LatchedPublisher` at ``key`` put, or ``None`` if none answers in time.

    Raises ``MessageError`` when the answer does not decode as ``msg_type``.
    """
    for reply in session.get(key, timeout=timeout_s, priority=priority_for(msg_type)):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), msg_type)
    return None


class Latest(Generic[M]):
    """Keeps only the newest decoded sample of a key (a ring of one), with its arrival time.

    With ``initial_timeout_s`` it first asks a :class:`LatchedPublisher` on the key for its
    last value (blocking up to that long), so a late joiner starts with the current state.
    """

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M], *,
                 initial_timeout_s: float | None = None) -> None:
        self.key = key
        self.msg_type = msg_type
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._value: M | None = None
        self._received_monotonic = 0.0
        self._count = 0
        self.decode_errors = 0
        self._sub = session.declare_subscriber(key, self._on_sample)
        if initial_timeout_s is not None:
            try:
                first = fetch_latest(session, key, msg_type, initial_timeout_s)
            except MessageError:
                first = None
                with self._lock:
                    self.decode_errors += 1
            if first is not None:
                self._store(first, only_if_empty=True)

    def _store(self, msg: M, only_if_empty: bool = False) -> None:
        with self._cond:
            if only_if_empty and self._count:
                return
            self._value = msg
            self._received_monotonic = time.monotonic()
            self._count += 1
            self._cond.notify_all()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.msg_type)
        except MessageError:
            with self._lock:
                self.decode_errors += 1
            return
        self._store(msg)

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
            while self._count <= newer_than or self._value is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise QueryTimeout(self.key, timeout_s)
                self._cond.wait(left)
            return self._value

    def undeclare(self) -> None:
        self._sub.undeclare()


def subscribe(session: zenoh.Session, key: str, msg_type: type[M], callback: Callable[[M], None],
              on_error: Callable[[MessageError], None] | None = None) -> zenoh.Subscriber:
    """Call ``callback`` with every decoded sample; undecodable ones go to ``on_error``.

    The callback runs on a zenoh thread: keep it short (hand long work to your own thread).
    """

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
    ``timeout_s`` must cover the handler's work (e.g. a whole trajectory for ``arm/execute``).
    """
    replies = session.get(key, payload=request.encode(), timeout=timeout_s, priority=priority_for(type(request)))
    for reply in replies:
        if reply.ok is None:
            raw = reply.err.payload.to_bytes() if reply.err is not None else b""
            try:
                err = decode(raw, ErrorReply)
            except MessageError:
                if b"imeout" in raw:  # zenoh's own "Timeout" error reply
                    raise QueryTimeout(key, timeout_s) from None
                raise TransportError(key, f"error reply: {raw[:200]!r}") from None
            raise RemoteError(key, err)
        payload = reply.ok.payload.to_bytes()
        if peek_schema(payload) == ErrorReply.SCHEMA:
            raise RemoteError(key, decode(payload, ErrorReply))
        return decode(payload, reply_type)
    raise QueryTimeout(key, timeout_s)


def _answer(q: zenoh.Query, key: str, request_type: type[M], handler: Callable[[M], Message]) -> None:
    """Decode, handle and reply to one query. Does not drop ``q``: the caller does."""

    def error(code: str, message: str) -> None:
        q.reply(key, ErrorReply(code, message, request_type.SCHEMA).encode())

    raw = q.payload.to_bytes() if q.payload is not None else b""
    try:
        req = decode(raw, request_type)
    except MessageError as exc:
        error("bad_request", str(exc))
        return
    try:
        rep = handler(req)
    except ServiceError as exc:
        error(exc.code, str(exc))
        return
    except Exception as exc:  # a bug in the handler: tell the caller, then let it propagate
        error("internal", f"{type(exc).__name__}: {exc}")
        raise
    if not isinstance(rep, Message):
        error("internal", f"handler returned {type(rep).__name__}, not a Message")
        raise TypeError(f"handler of {key} returned {type(rep).__name__}, not a Message")
    q.reply(key, rep.encode())


class WorkerQueryable(Generic[M]):
    """A queryable whose handler runs on worker threads, never on zenoh's.

    zenoh's callback only queues the :class:`zenoh.Query` (keeping it alive); a worker
    decodes it, calls ``handler``, replies and then drops the query, which finalizes it.
    At most ``max_workers`` handlers run at once; up to ``max_pending`` queries wait, and
    any further one is answered at once with ``ErrorReply(code="busy")``. ``undeclare()``
    stops accepting, answers the queued queries with ``code="unavailable"`` and joins the
    workers (up to ``join_timeout_s``; they are daemon threads, so a stuck handler cannot
    keep the process alive). An unexpected exception in a handler is answered with
    ``code="internal"`` and logged with its traceback; the worker keeps serving.
    """

    def __init__(self, session: zenoh.Session, key: str, request_type: type[M],
                 handler: Callable[[M], Message], *, complete: bool = True, max_workers: int = 1,
                 max_pending: int = 8, join_timeout_s: float = 2.0) -> None:
        if max_workers < 1 or max_pending < 0:
            raise ValueError("max_workers must be >= 1 and max_pending >= 0")
        self.key = key
        self.request_type = request_type
        self._handler = handler
        self._join_timeout_s = join_timeout_s
        self._pending: queue.Queue[zenoh.Query | None] = queue.Queue()
        self._slots = threading.Semaphore(max_workers + max_pending)
        self._closed = threading.Event()
        self.handled = 0
        self.failures = 0
        self._workers = [threading.Thread(target=self._work, name=f"serve:{key}:{i}", daemon=True)
                         for i in range(max_workers)]
        for t in self._workers:
            t.start()
        self._queryable = session.declare_queryable(key, self._on_query, complete=complete)

    def _on_query(self, q: zenoh.Query) -> None:
        if self._closed.is_set() or not self._slots.acquire(blocking=False):
            code, why = ("unavailable", "service stopping") if self._closed.is_set() else (
                "busy", "too many requests in progress")
            with q:
                q.reply(self.key, ErrorReply(code, why, self.request_type.SCHEMA).encode())
            return
        self._pending.put(q)

    def _work(self) -> None:
        while True:
            q = self._pending.get()
            if q is None:
                return
            try:
                if self._closed.is_set():
                    q.reply(self.key, ErrorReply("unavailable", "service stopping",
                                                 self.request_type.SCHEMA).encode())
                else:
                    _answer(q, self.key, self.request_type, self._handler)
                self.handled += 1
            except Exception:
                self.failures += 1
                log.exception("handler of %s failed (answered with code 'internal')", self.key)
            finally:
                q.drop()
                self._slots.release()

    def undeclare(self) -> None:
        self._closed.set()
        self._queryable.undeclare()
        for _ in self._workers:
            self._pending.put(None)
        deadline = time.monotonic() + self._join_timeout_s
        for t in self._workers:
            t.join(max(0.0, deadline - time.monotonic()))


@overload
def serve(session: zenoh.Session, key: str, request_type: type[M], handler: Callable[[M], Message],
          *, complete: bool = ..., threaded: Literal[False] = ...) -> zenoh.Queryable: ...


@overload
def serve(session: zenoh.Session, key: str, request_type: type[M], handler: Callable[[M], Message],
          *, complete: bool = ..., threaded: Literal[True], max_workers: int = ...,
          max_pending: int = ...) -> WorkerQueryable[M]: ...


def serve(session: zenoh.Session, key: str, request_type: type[M], handler: Callable[[M], Message],
          *, complete: bool = True, threaded: bool = False, max_workers: int = 1,
          max_pending: int = 8) -> zenoh.Queryable | WorkerQueryable[M]:
    """Declare a queryable that decodes ``request_type``, calls ``handler`` and replies.

    A request that does not decode, or a :class:`ServiceError` from the handler, is
    answered with an :class:`ErrorReply` (as a normal reply, so clients get the reason);
    the queryable keeps serving either way. Any other exception is a bug: the caller gets
    ``ErrorReply(code="internal")`` and the exception propagates (zenoh prints it).

    With ``threaded=False`` the handler runs on zenoh's thread, so it must return in
    milliseconds. With ``threaded=True`` it runs on a :class:`WorkerQueryable`'s threads
    (``max_workers`` at once, ``max_pending`` queued, the rest answered ``busy``).
    Both returned objects have ``undeclare()``.
    """
    if threaded:
        return WorkerQueryable(session, key, request_type, handler, complete=complete,
                               max_workers=max_workers, max_pending=max_pending)

    def _cb(q: zenoh.Query) -> None:
        with q:
            _answer(q, key, request_type, handler)

    return session.declare_queryable(key, _cb, complete=complete)


def serve_in_worker(session: zenoh.Session, key: str, request_type: type[M], handler: Callable[[M], Message],
                    *, complete: bool = True, max_workers: int = 1, max_pending: int = 8) -> WorkerQueryable[M]:
    """``serve(..., threaded=True)``: for handlers that take seconds."""
    return WorkerQueryable(session, key, request_type, handler, complete=complete,
                           max_workers=max_workers, max_pending=max_pending)


# --------------------------------------------------------------------------- liveliness

def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token (use ``ks.health(service)``); ``undeclare()`` it on exit."""
    return session.liveliness().declare_token(key)


class LivenessWatcher:
    """Tracks which services of one robot are up, from their ``ks.health(<service>)`` tokens.

    Declared with history, so services that were already up are seen at once. A service is
    up while at least one live token carries its name. ``on_change(service, up)`` is called
    on zenoh's thread for every change (keep it short).
    """

    def __init__(self, session: zenoh.Session, ks: KeySpace,
                 on_change: Callable[[str, bool], None] | None = None) -> None:
        self.key = ks.health_all
        self._on_change = on_change
        self._cond = threading.Condition()
        self._up: set[str] = set()
        self.changes = 0
        self._sub = session.liveliness().declare_subscriber(self.key, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        up = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if (service in self._up) == up:
                return
            if up:
                self._up.add(service)
            else:
                self._up.discard(service)
            self.changes += 1
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(service, up)

    def alive(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._up)

    def is_alive(self, service: str) -> bool:
        with self._cond:
            return service in self._up

    def wait_for(self, services: Iterable[str], timeout_s: float) -> None:
        """Block until every one of ``services`` is up; raises :class:`ServicesMissing`."""
        wanted = set(services)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not wanted <= self._up:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ServicesMissing(self.key, wanted - self._up, timeout_s)
                self._cond.wait(left)

    def wait_gone(self, service: str, timeout_s: float) -> None:
        """Block until ``service`` is down; raises :class:`QueryTimeout` if it stays up."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while service in self._up:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise QueryTimeout(f"{self.key} ({service} still up)", timeout_s)
                self._cond.wait(left)

    def undeclare(self) -> None:
        self._sub.undeclare()
