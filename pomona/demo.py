"""``pomona demo``: harvest a generated orchard scene in the digital twin, with the shipped model.

No flags needed. It starts the twin and every service as separate processes, prints one live
line per state change of the orchestrator and one per attempt, and a summary at the end.
Each service's output goes to ``runs/demo-<time>/<service>.log``; the attempt records to
``runs/demo-<time>/attempts.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

from pomona.common.service import StopOnSignals
from pomona.launch import Stack, StackConfig

SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "models"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona demo", description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1055, help="the generated scene (default 1055, a held-out seed)")
    p.add_argument("--scene", default=None, help="a scene file instead of a generated scene")
    p.add_argument("--perception", choices=("model", "oracle"), default="model",
                   help="model: the shipped weights (default); oracle: the twin's labels (no model error)")
    p.add_argument("--real-time", action="store_true", help="move the simulated arm in real time")
    p.add_argument("--perceive", choices=("batch", "every_pick"), default="batch")
    p.add_argument("--views", type=int, default=None, help="observation poses (1 = the start pose only)")
    p.add_argument("--out", default=None, help="run folder (default runs/demo-<time>)")
    p.add_argument("--timeout-s", type=float, default=1200.0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    records, summary_file = out / "attempts.jsonl", out / "summary.json"
    orch: tuple[str, ...] = ("--records", str(records), "--summary", str(summary_file), "--perceive", args.perceive)
    if args.views is not None:
        orch = (*orch, "--views", str(args.views))
    cfg = StackConfig(robot_id=f"demo{int(time.time()) % 100000}", seed=args.seed, scene_file=args.scene,
                      perception=args.perception, time_factor=1.0 if args.real_time else 0.0,
                      orchestrator_args=orch, log_dir=str(out), echo=("orchestrator",), show_health=False)
    stop = threading.Event()
    signals = StopOnSignals(stop, "demo").install()  # not Event.set() in the handler (see there)
    scene = args.scene or f"generated scene, seed {args.seed}"
    print(f"pomona demo: {scene}, perception={args.perception}, logs in {out}/", flush=True)
    stack = Stack(cfg)
    stack.start()
    code = 1
    try:
        print("starting: " + ", ".join(s.name for s in stack.specs) + " (each its own process)", flush=True)
        missing = stack.wait_healthy(timeout_s=240.0)
        if missing:
            print(f"these services did not come up: {', '.join(missing)}; see {out}/<service>.log", flush=True)
            for name in missing:
                log = out / f"{name}.log"
                if log.exists():
                    tail = log.read_text(errors="replace").strip().splitlines()[-5:]
                    print(f"--- {name}.log (last lines)\n" + "\n".join(tail), flush=True)
            return 2
        print("all services up; harvesting", flush=True)
        t0 = time.monotonic()
        while not stop.is_set() and time.monotonic() - t0 < args.timeout_s:
            rc = stack.wait_for_exit("orchestrator", 0.5)
            if rc is not None:
                code = rc
                break
            gone = {n: c for n, c in stack.exited().items() if n != "orchestrator"}
            if gone:
                print(f"a service exited: {gone}; see {out}/<service>.log", flush=True)
                break
    finally:
        stack.stop()
        signals.restore()
    if summary_file.exists():
        s = json.loads(summary_file.read_text())
        from pomona.bench.harvest import SceneRun, metrics
        from pomona.services.orchestrator.records import read_attempts

        atts = read_attempts(records) if records.exists() else []
        m = metrics([SceneRun("demo", 0, 0, s, atts, 0.0)])
        mt = m["motion_time_s"]
        print("\n=== summary ===", flush=True)
        print(f"final state      {s['final_state']}  ({s.get('detail', '')})")
        print(f"apples placed    {m['placed']} of {m['attempts']} attempts; outcomes {m['outcomes']}")
        if mt["mean"] is not None:
            print(f"motion time      mean {mt['mean']:.2f} s per placed apple (thesis 9.98 s)")
        if m["scene_update_ms"]["median"] is not None:
            print(f"scene update     median {m['scene_update_ms']['median']:.0f} ms (thesis 6838 ms)")
        print(f"hard collisions  {sum(1 for a in atts if a.get('hard_contacts', 0) > 0)} attempts; "
              f"soft contacts {m['soft_contacts']}")
        if m["position_error_mm"]["median"] is not None:
            print(f"position error   median {m['position_error_mm']['median']:.1f} mm vs the twin's truth (judge data)")
        print(f"records          {records}")
    return 0 if code == 0 else 1
