"""The one acquisition time (fsd_common.timebase) against the simulator's truth, through the real
path: simulated Net F/T box -> RDT/UDP -> bridge -> router -> recorder -> MCAP -> `fsd export`.

The simulator's /sim/truth carries, per drill record, the scene time the box sampled it. Host
receive stamps trail it by whatever the host is busy with (two CPU hogs here, on a 2-core machine);
the exported acquisition time must not."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services import netft_bridge, recorder, simulator
from services.recorder.export import export_trial, read_export
from tests.helpers import ServiceThread, wait_until

SESSION = """
recorder:
  pretrigger_s: 0.5
  postroll_s: 0.2
  reserve_mb: 1
  required: {default: []}
"""


def _status(s, keys):
    try:
        return call(s, keys, "recorder", "status", timeout_s=1.0)
    except ControlError:
        return None


@pytest.mark.parametrize("buffer", [1, 10], ids=["realtime", "buffered"])
def test_exported_acquisition_times_match_the_simulators_truth_under_load(make_session, router, tmp_path, buffer):
    """Also in RDT buffered mode (10 records a datagram, published as one batch payload): the file
    holds every record as its own message, and each gets its own acquisition time."""
    cfg = make_session(SESSION, sensors=("drill",), rates={"drill": 500}, sensor_keys={"rdt_buffer_size": buffer})
    router(cfg)
    services = [ServiceThread(simulator.run, cfg, "simulator").start(),
                ServiceThread(netft_bridge.run, cfg, "drill").start(),
                ServiceThread(recorder.run, cfg, "recorder").start()]
    keys = Keys(cfg.session)
    hogs: list[subprocess.Popen[bytes]] = []
    try:
        with open_session(cfg) as s:
            def drill_flowing():
                st = _status(s, keys)
                return st and st["streams"].get("/drill/measured_cf", {}).get("received", 0) > 400 and \
                    st["streams"].get("/sim/truth", {}).get("received", 0) > 400
            wait_until(drill_flowing, timeout=20, interval=0.1, what="drill and truth in the recorder")
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
            r = call(s, keys, "recorder", "start", {"label": "egg-point", "force": True}, timeout_s=10)
            time.sleep(3.0)
            call(s, keys, "recorder", "stop", {}, timeout_s=10)
            wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle", timeout=15, what="trial done")
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        for svc in reversed(services):
            svc.stop()
    trial = read_trial(r["path"])
    files = {f.name.split(".")[-2]: f for f in export_trial(trial, "parquet", tmp_path / "out")}
    drill = read_export(files["drill_measured_cf"])
    truth = read_export(files["sim_truth"])
    true_ns = dict(zip(truth["ft_seq"].tolist(), truth["stamp"].tolist(), strict=False))
    assert (np.diff(drill["seq"].to_numpy()) == 1).all(), "every record its own message, none lost"
    rows = drill[drill["ft_seq"].isin(true_ns)]
    assert len(rows) > 0.9 * len(drill) > 1000
    truth_ns = rows["ft_seq"].map(true_ns).to_numpy(np.int64)
    acq_err_ms = (rows["acq_time"].to_numpy(np.int64) - truth_ns) / 1e6
    stamp_err_ms = (rows["stamp"].to_numpy(np.int64) - truth_ns) / 1e6
    print(f"acquisition-time error max {np.abs(acq_err_ms).max():.3f} ms; receive stamps p99 "
          f"{np.percentile(stamp_err_ms, 99):.2f} ms, max {stamp_err_ms.max():.2f} ms")
    # the counter's 7 kHz tick (0.14 ms) and loopback's least delay are all that is left
    worst = int(np.argmax(np.abs(acq_err_ms)))
    assert np.abs(acq_err_ms).max() < 1.0, (  # what a failure needs for a diagnosis, seen once in CI
        np.abs(acq_err_ms).max(), np.percentile(stamp_err_ms, 99), int((np.abs(acq_err_ms) > 1.0).sum()),
        f"worst row {worst} of {len(rows)}: ft_seq {int(rows['ft_seq'].iloc[worst])}, rdt_seq "
        f"{int(rows['rdt_seq'].iloc[worst])}, stamp error {stamp_err_ms[worst]:.3f} ms; truth rows with that "
        f"ft_seq: {int((truth['ft_seq'] == rows['ft_seq'].iloc[worst]).sum())}; "
        f"method {trial.acquisition_time('/drill/measured_cf').method} "
        f"({getattr(trial.acquisition_time('/drill/measured_cf').dejitter, 'reason', '')}); ft_seq steps not "
        f"increasing in file order: {int((np.diff(drill['ft_seq'].to_numpy()) <= 0).sum())}")
    assert np.percentile(stamp_err_ms, 99) > np.percentile(np.abs(acq_err_ms), 99)
    # seconds since the start, on the same clock
    np.testing.assert_allclose(rows["t"].to_numpy(), (rows["acq_time"].to_numpy(np.int64) - trial.start_ns) / 1e9)
    assert trial.acquisition_time("/drill/measured_cf").method == "box-counter"
