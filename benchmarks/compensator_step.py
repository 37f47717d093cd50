"""The compensator worker's batch step, stage by stage, in one process: where a 7 kHz batch's time goes.

A real `Compensator` (the synthetic Bernstein 4 + MLP 6-32-32-6 artifact, a zenoh peer session that
nobody listens to) is fed what its rings would hold at 7 kHz in RDT buffered mode: per step one
drill payload of `--batch` records, one wrist payload of as many, one robot state. Its `_step` runs
as the worker runs it, after `--idle` seconds asleep (the time between two datagrams at 7 kHz with
40 records is 5.7 ms; on this VM the first work after an idle costs several times what it costs
warm). Each stage is timed where the worker calls it, and every garbage collection is timed with
`gc.callbacks`, with the start-up objects frozen as the service does (fsd_common.gcwatch) and, with
`--no-freeze`, not.

The baseline, in the same run: what the bare relay of benchmarks/compensator.py does per step
(take the payload, publish it), with the same idle.

    python benchmarks/compensator_step.py [--steps 1500] [--batch 40] [--idle 0.0057] [--no-freeze]
"""

from __future__ import annotations

import argparse
import collections
import gc
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fsd_common.calibration.artifact import save_artifact  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.messages import JointState, WrenchSample, pack_batch  # noqa: E402
from fsd_common.service import Publisher, ServiceRuntime  # noqa: E402
from fsd_common.timebase import FT_RATE_HZ  # noqa: E402
from services.compensator import service as service_module  # noqa: E402
from services.compensator.config import Settings  # noqa: E402
from services.compensator.oracle import synthetic_artifact  # noqa: E402

JOINTS = ("x", "y", "z", "roll", "tilt")


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


class Ring:
    """What the worker reads of a zenoh ring channel (`try_recv`), filled by this script."""

    def __init__(self) -> None:
        self.items: collections.deque[_Sample] = collections.deque()

    def put(self, data: bytes) -> None:
        self.items.append(_Sample(data))

    def try_recv(self) -> _Sample | None:
        return self.items.popleft() if self.items else None


class Feed:
    """Drill and wrist batches with stamps and box counters as a 7 kHz box gives them, and robot states."""

    def __init__(self, batch: int) -> None:
        self.batch = batch
        self.seq = {"drill": 0, "wrist": 0}
        self.ft_seq = {"drill": 1000, "wrist": 5000}
        self.robot_seq = 0

    def wrenches(self, sensor: str) -> bytes:
        now = time.time_ns()
        period = 1_000_000_000 // FT_RATE_HZ
        out = []
        for k in range(self.batch):
            self.seq[sensor] += 1
            self.ft_seq[sensor] += 1
            out.append(WrenchSample(stamp=now - (self.batch - 1 - k) * period, seq=self.seq[sensor],
                                    rdt_seq=self.seq[sensor], ft_seq=self.ft_seq[sensor], status=0,
                                    force=(0.5 + 1e-3 * k, -1.0, -2.5), torque=(0.01, 0.02, 0.0),
                                    frame=sensor).encode())
        return pack_batch(out)

    def robot(self) -> bytes:
        self.robot_seq += 1
        return JointState(stamp=time.time_ns(), seq=self.robot_seq, name=JOINTS, position=(0.0, 0.0, 0.0, 0.1, -0.1),
                          velocity=(0.0,) * 5, enabled=True).encode()


class Stages:
    """Wall time per call of the functions the worker's step goes through, where it calls them."""

    def __init__(self) -> None:
        self.times: dict[str, list[int]] = collections.defaultdict(list)
        self.on = False

    def wrap(self, owner: Any, name: str, label: str) -> None:
        inner: Callable[..., Any] = getattr(owner, name)
        times, clock = self.times[label], time.perf_counter_ns

        def timed(*args: Any, **kwargs: Any) -> Any:
            t = clock()
            try:
                return inner(*args, **kwargs)
            finally:
                if self.on:
                    times.append(clock() - t)

        setattr(owner, name, timed)


class Collections:
    """Every garbage collection while `on`, by generation, and its pause."""

    def __init__(self) -> None:
        self.pauses: dict[int, list[int]] = collections.defaultdict(list)
        self.on = False
        self._t = 0
        gc.callbacks.append(self._cb)

    def _cb(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t = time.perf_counter_ns()
        elif self.on:
            self.pauses[info["generation"]].append(time.perf_counter_ns() - self._t)


def stats(ns: list[int]) -> str:
    a = np.asarray(ns) / 1e3
    return f"mean {a.mean():7.1f}  p50 {np.median(a):7.1f}  p99 {np.percentile(a, 99):7.1f} µs"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=40)
    ap.add_argument("--idle", type=float, default=40 / FT_RATE_HZ, help="s asleep before each step")
    ap.add_argument("--no-freeze", action="store_true", help="leave the start-up objects to the collector")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="fsd-step-"))
    art = tmp / "current.fsdcal"
    save_artifact(synthetic_artifact(1), art)
    (tmp / "s.yaml").write_text(f"session: step\nzenoh:\n  router: tcp/127.0.0.1:9\ncompensator:\n  artifact: {art}\n")
    cfg = load_config(tmp / "s.yaml")
    import zenoh

    zc = zenoh.Config()
    zc.insert_json5("mode", '"peer"')
    zc.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(zc)  # nobody listens: the puts cost what they cost the publisher
    rt = ServiceRuntime(cfg, "compensator", "step", session=session).__enter__()
    comp = service_module.Compensator(rt, Settings.from_config(cfg))
    comp._initial_load()
    wrist_ring, robot_ring = Ring(), Ring()
    comp.intake.wrist_rx, comp.intake.robot_rx = wrist_ring, robot_ring
    relay_pub = Publisher(session, "fsd/step/bench/relay", cache_samples=100)

    stages = Stages()
    for owner, name, label in (
            (comp, "_step", "the whole step"), (comp.intake, "drain_aux", "  wrist and robot rings drained"),
            (comp.intake, "_on_wrist", "    a wrist batch"), (comp.intake, "_on_robot", "    a robot state"),
            (comp.intake, "drills", "  drill batch decoded, paired on its counter"),
            (comp.poses, "at_many", "  poses at the drill samples"), (comp.wrists, "at_many", "  wrists at them"),
            (service_module, "compensate_rows", "  compensated (compensate_rows)"),
            (comp, "_batch_tips", "  tip structs"), (service_module, "encode_wire", "  tips encoded"),
            (comp.tip_pub, "put", "  tips published")):
        stages.wrap(owner, name, label)
    relay: list[int] = []
    feed = Feed(a.batch)
    gcs = Collections()
    if not a.no_freeze:
        gc.collect()
        gc.freeze()
    warmup = min(300, a.steps // 5)
    clock = time.perf_counter_ns
    for i in range(a.steps + warmup):
        stages.on = gcs.on = i >= warmup
        wrist_ring.put(feed.wrenches("wrist"))
        robot_ring.put(feed.robot())
        drill = feed.wrenches("drill")
        time.sleep(a.idle)
        with comp._lock:
            comp._step([drill])
        time.sleep(a.idle)
        t = clock()
        relay_pub.put(_Sample(drill).payload.to_bytes())  # the relay's step: the bytes out of the sample, put
        if i >= warmup:
            relay.append(clock() - t)
    gcs.on = stages.on = False
    print(f"compensator worker step: {a.steps} steps of {a.batch} drill + {a.batch} wrist records and one robot "
          f"state, each after {a.idle * 1e3:.1f} ms asleep; start-up objects {'not ' if a.no_freeze else ''}frozen")
    for label, ns in stages.times.items():
        if ns:
            print(f"  {label:48s} n={len(ns):5d}  {stats(ns)}")
    print(f"  {'bare relay step (the same payload published)':48s} n={len(relay):5d}  {stats(relay)}")
    step = np.median(stages.times["the whole step"])
    print(f"  ratio step / bare relay step (p50): {step / np.median(relay):.1f}")
    for gen in (0, 1, 2):
        p = gcs.pauses.get(gen, [])
        longest = f", longest {max(p) / 1e3:.0f} µs, mean {np.mean(p) / 1e3:.0f} µs" if p else ""
        print(f"  garbage collections, generation {gen}: {len(p)}{longest}")
    counters = comp.counters
    print(f"  tips published {counters.published}, batched {counters.batched}")
    rt.__exit__(None, None, None)
    session.close()


if __name__ == "__main__":
    main()
