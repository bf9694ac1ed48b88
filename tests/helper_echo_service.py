"""A tiny service run as its own process by tests/test_transport.py: exercises run_service.

``python tests/helper_echo_service.py --robot-id R [--slow-s S] [--hang-on-exit]``

* ``arm_stop`` (StopRequest -> StopReply echoing the reason), answered on a worker thread
  after ``--slow-s`` seconds;
* ``orchestrator_state``: a LatchedPublisher put at 20 Hz by a Periodic;
* ``--hang-on-exit`` adds a resource whose release never returns (tests the exit watchdog).
"""

from __future__ import annotations

import sys
import threading
import time

from pomona.common.messages import FsmState, StopReply, StopRequest
from pomona.common.service import Periodic, run_service, service_parser
from pomona.common.transport import LatchedPublisher, serve


def main(argv: list[str]) -> int:
    parser = service_parser("echo", "test helper")
    parser.add_argument("--slow-s", type=float, default=0.0)
    parser.add_argument("--hang-on-exit", action="store_true")

    def build(session, ks, args):
        def handle(req: StopRequest) -> StopReply:
            time.sleep(args.slow_s)
            return StopReply(stopped=True, message=f"echo:{req.reason}")

        state = LatchedPublisher(session, ks.orchestrator_state, FsmState)
        n = [0]

        def tick() -> None:
            n[0] += 1
            state.put(FsmState(stamp_ns=time.time_ns(), state="RUNNING", attempts=n[0]))

        out = [serve(session, ks.arm_stop, StopRequest, handle, threaded=True), state, Periodic(0.05, tick)]
        if args.hang_on_exit:
            out.insert(0, lambda: threading.Event().wait())
        return out

    return run_service("echo", build, argv, parser=parser, exit_timeout_s=2.0,
                       ready=lambda ctx: print("READY", flush=True))


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
