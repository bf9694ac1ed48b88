"""The lifecycle of a service process, and nothing else.

Every service's ``main(argv)`` is a few lines::

    def build(session, ks, args):
        core = Planner(...)                      # pure logic, no zenoh
        return [serve(session, ks.planner_plan, PlanRequest, core.plan, threaded=True),
                TypedPublisher(session, ks.planner_scene, PlanningSceneSummary)]

    def main(argv):
        return run_service("planner", build, argv)

:func:`run_service` parses the common options (``--robot-id``, ``--zenoh-mode``,
``--connect``, ``--listen``, ``--config``, plus whatever a service adds to
:func:`service_parser`), opens the session with :func:`transport.open_session`, calls
``build``, then declares the liveliness token ``ks.health(name)`` (so "up" means "ready
to serve"), and waits. On SIGTERM or SIGINT (or :meth:`ServiceContext.stop`) it
undeclares the token first (others see the service go at once), then everything ``build``
returned, in reverse order, and closes the session, so the process exits promptly. A
second signal, or a shutdown that takes longer than ``exit_timeout_s``, ends the process
at once with status 130 or 70 (or 1, from the GIL-free backstop of :func:`exit_watchdog`).

``build`` may return anything with ``undeclare()`` or ``close()``, or a plain callable
(called at shutdown). :class:`Periodic` runs a function at a fixed rate on its own thread
(state publishers at 50-100 Hz) and stops when the service does; if one of them fails, the
service stops and exits with status 1.
"""

from __future__ import annotations

import argparse
import faulthandler
import inspect
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from types import FrameType
from typing import Any, Protocol, runtime_checkable

import zenoh

from .keys import KeySpace
from .transport import TransportConfig, declare_token, open_session

log = logging.getLogger(__name__)

ENV_ROBOT_ID = "POMONA_ROBOT_ID"


@runtime_checkable
class Undeclarable(Protocol):
    def undeclare(self) -> Any: ...


@runtime_checkable
class Closable(Protocol):
    def close(self) -> Any: ...


Resource = Undeclarable | Closable | Callable[[], Any]
Build = Callable[..., Iterable[Resource] | None]


def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the options every service shares. Their defaults come from the environment."""
    g = parser.add_argument_group("robot and zenoh")
    g.add_argument("--robot-id", default=os.environ.get(ENV_ROBOT_ID, "default"),
                   help=f"robot namespace of every key (env {ENV_ROBOT_ID}; default %(default)s)")
    g.add_argument("--zenoh-mode", choices=("peer", "client", "router"), default=None,
                   help="zenoh mode (env POMONA_ZENOH_MODE; default peer)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable; env POMONA_ZENOH_CONNECT)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; env POMONA_ZENOH_LISTEN)")
    g.add_argument("--config", default=None, metavar="FILE",
                   help="zenoh JSON5 config file: TLS, users, access control (env POMONA_ZENOH_CONFIG)")
    return parser


def service_parser(name: str, description: str | None = None) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` for ``pomona <name>`` with the common options already added."""
    return add_common_args(argparse.ArgumentParser(prog=f"pomona {name}", description=description))


def transport_config_from_args(args: argparse.Namespace, env: dict[str, str] | None = None) -> TransportConfig:
    """Environment first (``TransportConfig.from_env``), then the command line overrides it."""
    cfg = TransportConfig.from_env(env)
    updates: dict[str, Any] = {}
    if getattr(args, "zenoh_mode", None):
        updates["mode"] = args.zenoh_mode
    if getattr(args, "connect", None):
        updates["connect"] = tuple(args.connect)
    if getattr(args, "listen", None):
        updates["listen"] = tuple(args.listen)
    if getattr(args, "config", None):
        updates["config_file"] = args.config
    return replace(cfg, **updates)


class Periodic:
    """Call ``fn()`` every ``period_s`` on a daemon thread until :meth:`close`.

    Ticks are scheduled on a fixed grid (no drift); when ``fn`` overruns, missed ticks are
    skipped, not queued (``overruns`` counts them). An exception from ``fn`` stops the loop
    and is re-raised by :meth:`close`.
    """

    def __init__(self, period_s: float, fn: Callable[[], Any], name: str = "periodic") -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.period_s = period_s
        self._fn = fn
        self._stop = threading.Event()
        self.ticks = 0
        self.overruns = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._fn()
            except BaseException as exc:  # handed to close(), which re-raises it
                self.error = exc
                return
            self.ticks += 1
            next_t += self.period_s
            now = time.monotonic()
            if now > next_t:
                missed = int((now - next_t) / self.period_s) + 1
                self.overruns += missed
                next_t += missed * self.period_s
            self._stop.wait(next_t - now)

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)
        if self.error is not None:
            raise RuntimeError(f"periodic task {self._thread.name!r} failed") from self.error


@dataclass
class ServiceContext:
    """What a running service holds: its name, keys, session and parsed arguments."""

    name: str
    ks: KeySpace
    session: zenoh.Session
    args: argparse.Namespace
    stop_event: threading.Event = field(default_factory=threading.Event)

    def stop(self) -> None:
        """Ask the service to shut down (as SIGTERM does)."""
        self.stop_event.set()

    @property
    def stopping(self) -> bool:
        return self.stop_event.is_set()


def _call_build(build: Build, ctx: ServiceContext) -> list[Resource]:
    n_params = len(inspect.signature(build).parameters)
    if n_params == 2:
        out = build(ctx.session, ctx.ks)
    elif n_params == 3:
        out = build(ctx.session, ctx.ks, ctx.args)
    elif n_params == 1:
        out = build(ctx)
    else:
        raise TypeError("build must take (session, ks), (session, ks, args) or (ctx)")
    resources = list(out or [])
    for r in resources:
        if not (isinstance(r, (Undeclarable, Closable)) or callable(r)):
            raise TypeError(f"build returned {type(r).__name__}, which has neither undeclare() nor close()")
    return resources


def release(resources: Iterable[Resource]) -> list[BaseException]:
    """Undeclare / close / call each resource in reverse order; returns the errors raised."""
    errors: list[BaseException] = []
    for r in reversed(list(resources)):
        try:
            if isinstance(r, Undeclarable):
                r.undeclare()
            elif isinstance(r, Closable):
                r.close()
            else:
                r()
        except Exception as exc:  # keep releasing the rest; every error is reported by the caller
            errors.append(exc)
    return errors


def run_service(name: str, build: Build, argv: list[str] | None = None, *,
                parser: argparse.ArgumentParser | None = None, description: str | None = None,
                exit_timeout_s: float = 5.0, ready: Callable[[ServiceContext], None] | None = None,
                ) -> int:
    """Run service ``name`` until SIGTERM/SIGINT; returns the process exit status.

    ``build`` is called as ``build(session, ks)``, ``build(session, ks, args)`` or
    ``build(ctx)`` (by its number of parameters) and returns what to release at the end.
    ``parser`` (from :func:`service_parser`) adds service-specific options. ``ready`` is
    called once the token is declared (tests, launchers). Signals are only installed when
    called from the main thread; elsewhere stop it with ``ctx.stop()`` from ``ready``.
    """
    parser = parser or service_parser(name, description)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    ks = KeySpace(args.robot_id)
    health_key = ks.health(name)
    session = open_session(transport_config_from_args(args))
    ctx = ServiceContext(name, ks, session, args)

    signals = StopOnSignals(ctx.stop_event, name, second_exit_code=130).install()
    resources: list[Resource] = []
    token = None
    try:
        resources = _call_build(build, ctx)
        token = declare_token(session, health_key)
        log.info("%s up on %s", name, health_key)
        if ready is not None:
            ready(ctx)
        while not ctx.stop_event.wait(0.2):
            if any(isinstance(r, Periodic) and r.error is not None for r in resources):
                log.error("%s: a periodic task failed; stopping", name)
                break
    finally:
        with exit_watchdog(name, exit_timeout_s):
            errors = release(list(resources) + ([token] if token is not None else []))  # token goes first
            session.close()
        signals.restore()
    for exc in errors:
        log.error("%s: releasing a resource failed: %r", name, exc)
    return 1 if errors else 0


class StopOnSignals:
    """Sets ``event`` on SIGTERM / SIGINT, for a process whose main thread waits for it.

    The signal handler runs on the main thread between two bytecodes, which may be inside ``event.wait``
    while that holds the event's lock; a handler that called ``event.set()`` there would wait for a lock
    its own thread holds, for ever (seen: a service that never exited after SIGTERM, about one run in 20).
    So the handler only writes the signal's number to a pipe, and a relay thread sets the event. A second
    signal ends the process at once with ``second_exit_code`` when one is given. :meth:`install` does
    nothing off the main thread (only it can install handlers); :meth:`restore` puts the previous
    handlers back. Also a context manager."""

    def __init__(self, event: threading.Event, name: str = "", signals: tuple[signal.Signals, ...] = (
                 signal.SIGTERM, signal.SIGINT), second_exit_code: int | None = None) -> None:
        self.event, self.name, self.signals, self.second_exit_code = event, name, signals, second_exit_code
        self.received = 0  # signals handled (written by the handler only)
        self._previous: dict[signal.Signals, Any] = {}
        self._pipe: tuple[int, int] | None = None
        self._relay: threading.Thread | None = None

    def install(self) -> StopOnSignals:
        if threading.current_thread() is not threading.main_thread() or self._pipe is not None:
            return self
        self._pipe = os.pipe()
        self._relay = threading.Thread(target=self._relay_loop, args=(self._pipe[0],), daemon=True,
                                       name=f"{self.name or 'stop'}-signals")
        self._relay.start()
        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        # no locks here (see the class docstring): a counter, os._exit or a write to the pipe
        self.received += 1
        if self.received > 1 and self.second_exit_code is not None:
            os._exit(self.second_exit_code)
        if self._pipe is not None:
            os.write(self._pipe[1], bytes([signum & 0xFF]))

    def _relay_loop(self, fd: int) -> None:
        while data := os.read(fd, 1):
            log.info("%s: signal %d, stopping", self.name or "process", data[0])
            self.event.set()

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
        if self._pipe is not None:
            os.close(self._pipe[1])  # the relay reads the end of the pipe and returns
            if self._relay is not None:
                self._relay.join(timeout=2.0)
            os.close(self._pipe[0])
            self._pipe, self._relay = None, None

    def __enter__(self) -> StopOnSignals:
        return self.install()

    def __exit__(self, *_exc: object) -> None:
        self.restore()


# The C-level backstop behind exit_watchdog's timer: faulthandler's own thread, which needs no GIL.
EXIT_BACKSTOP_S = 2.0
_backstop_lock = threading.Lock()
_backstop_armed = False


@contextmanager
def exit_watchdog(name: str, timeout_s: float = 5.0) -> Iterator[None]:
    """Bound a process's shutdown: wrap the closing of its resources and session in this.

    If the block has not finished after ``timeout_s``, every thread's stack is written to stderr
    (so a hang can be diagnosed from the log) and the process exits at once with status 70.
    That timer runs Python, so it cannot fire while a native call holds the GIL (a binding that
    blocks without releasing it); for that case faulthandler's watchdog thread, which needs no
    GIL, dumps the stacks ``EXIT_BACKSTOP_S`` later and exits with status 1. faulthandler has one
    such watchdog per process, so a nested or concurrent ``exit_watchdog`` has the timer only.
    For the services whose ``main`` does not use :func:`run_service`.
    """
    global _backstop_armed
    if not timeout_s > 0:
        raise ValueError(f"exit_watchdog: timeout_s must be > 0 s, got {timeout_s!r}")
    timer = threading.Timer(timeout_s, _force_exit, args=(name, timeout_s))
    timer.daemon = True
    with _backstop_lock:
        backstop = not _backstop_armed
        if backstop:
            faulthandler.dump_traceback_later(timeout_s + EXIT_BACKSTOP_S, exit=True, file=_stderr_fd())
            _backstop_armed = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        timer.join()  # its thread is gone before the interpreter shuts down
        if backstop:
            with _backstop_lock:
                faulthandler.cancel_dump_traceback_later()
                _backstop_armed = False


def _stderr_fd() -> int:
    """The file descriptor behind sys.stderr, or 2 where it has none (a test's in-memory capture)."""
    try:
        return sys.stderr.fileno()
    except (AttributeError, ValueError, OSError):
        return 2


class StallWatch:
    """Writes every thread's stack to stderr once when a watched piece of work runs longer than ``limit_s``
    or the process's resident memory passes ``rss_limit_mb``: the trace a hang or a runaway allocation
    otherwise never leaves (an OOM kill prints nothing of the process's own). It only reports; the work
    goes on. Wrap the work in :meth:`busy`; :meth:`close` stops the watching thread. The watching thread
    runs Python, so work that holds the GIL throughout is reported when it lets go of it.
    """

    def __init__(self, name: str, limit_s: float = 30.0, rss_limit_mb: float = 4096.0,
                 period_s: float = 1.0) -> None:
        if not (limit_s > 0 and rss_limit_mb > 0 and period_s > 0):
            raise ValueError(f"StallWatch: limit_s, rss_limit_mb and period_s must be > 0, got {limit_s}, "
                             f"{rss_limit_mb}, {period_s}")
        self.name, self.limit_s, self.rss_limit_mb, self.period_s = name, limit_s, rss_limit_mb, period_s
        self._busy: dict[int, tuple[str, float]] = {}  # thread id -> (what, since), monotonic
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.reports = 0
        self._rss_reported = False
        self._stalls_reported: set[tuple[int, float]] = set()
        self._thread = threading.Thread(target=self._watch, name=f"{name}-stall-watch", daemon=True)
        self._thread.start()

    @contextmanager
    def busy(self, what: str) -> Iterator[None]:
        key = threading.get_ident()
        with self._lock:
            self._busy[key] = (what, time.monotonic())
        try:
            yield
        finally:
            with self._lock:
                self._busy.pop(key, None)

    def _watch(self) -> None:
        while not self._stop.wait(self.period_s):
            now = time.monotonic()
            with self._lock:
                stalled = [(k, w, t0) for k, (w, t0) in self._busy.items()
                           if now - t0 > self.limit_s and (k, t0) not in self._stalls_reported]
                self._stalls_reported.update((k, t0) for k, _, t0 in stalled)
            rss = rss_mb()
            if stalled:
                what = "; ".join(f"{w} for {now - t0:.0f} s" for _, w, t0 in stalled)
                self._report(f"busy longer than {self.limit_s:.3g} s: {what} (rss {rss:.0f} MB)")
            if rss > self.rss_limit_mb and not self._rss_reported:
                self._rss_reported = True
                with self._lock:
                    what = "; ".join(f"{w} for {now - t0:.1f} s" for w, t0 in self._busy.values()) or "nothing watched"
                self._report(f"resident memory {rss:.0f} MB > {self.rss_limit_mb:.0f} MB, busy: {what}")

    def _report(self, message: str) -> None:
        self.reports += 1
        names = {t.ident: t.name for t in threading.enumerate()}
        stacks = [f"thread {names.get(ident, ident)} (most recent call last):\n" + "".join(traceback.format_stack(frame))
                  for ident, frame in sys._current_frames().items() if ident != threading.get_ident()]
        sys.stderr.write(f"pomona {self.name}: {message}; the threads' stacks follow\n" + "\n".join(stacks))
        sys.stderr.flush()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def rss_mb() -> float:
    """This process's resident memory in MB (Linux /proc; 0 where it cannot be read)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


def _force_exit(name: str, timeout_s: float) -> None:
    sys.stderr.write(f"pomona {name}: shutdown took more than {timeout_s:.3g} s, exiting now; "
                     "the threads' stacks follow\n")
    sys.stderr.flush()
    faulthandler.dump_traceback(file=_stderr_fd(), all_threads=True)
    sys.stderr.flush()
    os._exit(70)
