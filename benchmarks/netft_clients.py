"""Why fsd drives RDT itself instead of pynetft: the same simulated box, both clients, same run.

The simulated box (services/simulator/boxes.py: real RDT over UDP + netftapi2.xml over HTTP) is
driven three ways:
  1. faults:   1000 Hz with 3 % loss, 40 junk datagrams/s, 5 % status errors, for 4 s
  2. 7 kHz:    clean stream at 7000 Hz for 4 s
  3. restart:  500 Hz, the box power-cycles (forgets its client, 0.5 s down)
For each client it prints records the box generated, delivered, counted lost, and the balance
(generated - delivered - lost: records that vanished without being counted), plus CPU per record
(this process: client + box) and the time to resume after the box is back.

    python benchmarks/netft_clients.py
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pynetft  # noqa: E402

from fsd_common import netft  # noqa: E402
from services.simulator.boxes import BoxFaults, SimNetFTBox  # noqa: E402
from services.simulator.scene import ConstantScene  # noqa: E402

WRENCH = (1.0, 2.0, 3.0, 0.01, 0.02, 0.03)


class PynetftRunner:
    name = "pynetft 2.1"

    def __init__(self, box: SimNetFTBox, on: Callable[[], None]) -> None:
        cfg = pynetft.Config(sensor_host="127.0.0.1", rdt_port=box.port, http_port=box.http_port,
                             reconnect_initial_delay=0.1, reconnect_max_delay=0.5,
                             deliver_samples_with_error_status=True)
        self.client = pynetft.Client(cfg, queue_size=65536, callback=lambda s: on())

    def __enter__(self) -> PynetftRunner:
        self.client.start()
        return self

    def lost(self) -> int:
        return self.client.health().lost_count

    def __exit__(self, *a: object) -> None:
        self.client.stop()


class FsdRunner:
    name = "fsd RdtClient"

    def __init__(self, box: SimNetFTBox, on: Callable[[], None]) -> None:
        cal, _ = netft.fetch_calibration("127.0.0.1", box.http_port)
        self.client = netft.RdtClient("127.0.0.1", box.port, cal, lambda batch: [on() for _ in batch])
        self.thread = threading.Thread(target=self.client.run, daemon=True)

    def __enter__(self) -> FsdRunner:
        self.thread.start()
        return self

    def lost(self) -> int:
        return self.client.counters.lost

    def __exit__(self, *a: object) -> None:
        self.client.stop()
        self.thread.join(2)


def accounting(runner_cls: type, rate: float, faults: BoxFaults) -> str:
    got = [0]
    with SimNetFTBox("drill", ConstantScene({"drill": WRENCH}), rate_hz=rate, faults=faults, seed=5) as box:
        t0 = time.process_time()
        with runner_cls(box, lambda: got.__setitem__(0, got[0] + 1)) as r:
            time.sleep(4)
            box.faults.loss = box.faults.junk_hz = box.faults.status_error = 0.0
            time.sleep(0.3)
            box.silence(3600)
            time.sleep(0.5)
            lost = r.lost()
        cpu = time.process_time() - t0
        gen = box.counters.generated
    return (f"generated {gen:6d}  delivered {got[0]:6d}  lost {lost:4d}  unaccounted {gen - got[0] - lost:5d}  "
            f"CPU/record {cpu / max(got[0], 1) * 1e6:5.0f} µs")


def recovery(runner_cls: type) -> str:
    last = [0.0]
    with SimNetFTBox("drill", ConstantScene({"drill": WRENCH}), rate_hz=500) as box, \
            runner_cls(box, lambda: last.__setitem__(0, time.monotonic())):
        deadline = time.monotonic() + 5
        while last[0] == 0.0 and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.3)
        box.reboot(downtime_s=0.5)
        back = time.monotonic() + 0.5
        deadline = back + 10
        while last[0] < back and time.monotonic() < deadline:
            time.sleep(0.002)
    return f"resumed {last[0] - back:.2f} s after the box was back" if last[0] >= back else "did not resume in 10 s"


def main() -> None:
    for runner in (PynetftRunner, FsdRunner):
        print(f"{runner.name}")
        print("  faults  " + accounting(runner, 1000, BoxFaults(loss=0.03, junk_hz=40, status_error=0.05)))
        print("  7 kHz   " + accounting(runner, 7000, BoxFaults()))
        print("  restart " + recovery(runner))


if __name__ == "__main__":
    import logging

    logging.disable(logging.WARNING)
    main()
