"""A burst beyond the bounded queue is counted, not blocking; the calibration artifact in force is attached."""

from __future__ import annotations

import json
import time

import zenoh

from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.messages import Health, WrenchSample
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services import recorder
from services.compensator.messages import CompensatorStatus
from tests.helpers import ServiceThread, wait_until


def _try(s, keys, command, args=None):
    try:
        return call(s, keys, "recorder", command, args or {}, timeout_s=1.0)
    except ControlError:
        return None


def test_overflow_counted_and_calibration_attached(make_session, router, tmp_path):
    artifact = tmp_path / "history" / "cal-abc123.fsdcal"
    artifact.parent.mkdir()
    artifact.write_bytes(b"FSDCAL\x00 exact bytes in force")
    cfg = make_session("recorder:\n  pretrigger_s: 0\n  postroll_s: 0.1\n  reserve_mb: 1\n  queue_max: 20\n",
                       sensors=("drill",))
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    keys = Keys(cfg.session)
    comp = CompensatorStatus(stamp=time.time_ns(), name="compensator", state="ok", calibration="cal-abc123", source="push",
                             loaded_at=1, artifact_path=str(artifact), watch_path="", info={"kind": "test"},
                             offset=(0.0,) * 6, rezero_stamp=0, rezero_pose=(0.0, 0.0), last_refusal="",
                             refused_at=0, send_tip=False, scheduling="other", counters={}, latency={}, motion_model={}, in_domain=1.0)
    health: list[Health] = []
    try:
        with open_session(cfg) as s:
            s.declare_subscriber(keys.health("recorder", "recorder"),
                                 lambda smp: health.append(Health.decode(smp.payload.to_bytes())))
            wait_until(lambda: _try(s, keys, "status"), timeout=10, what="recorder control")
            pub = s.declare_publisher(keys.status("compensator"))
            pub.put(comp.encode())
            wait_until(lambda: (_try(s, keys, "status") or {}).get("streams", {}).get("/compensator/status"),
                       timeout=5, what="compensator status seen")
            r = call(s, keys, "recorder", "start", {"label": "burst", "force": True})
            drill = s.declare_publisher(keys.measured_cf("drill"), congestion_control=zenoh.CongestionControl.BLOCK)
            n = 20000
            for i in range(n):  # as fast as one session can put: far beyond a 20-sample queue
                drill.put(WrenchSample(stamp=time.time_ns(), seq=i + 1, rdt_seq=i, ft_seq=i, status=0, force=(0.0, 0.0, 1.0),
                                        torque=(0.0, 0.0, 0.0), frame="drill").encode())
            st = wait_until(lambda: (x := _try(s, keys, "status")) and x["overflow"] > 0 and x, timeout=5,
                            what="overflow counted")
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (_try(s, keys, "status") or {}).get("state") == "idle", timeout=5, what="idle")
            wait_until(lambda: any(h.counters.get("overflow", 0) > 0 for h in health), timeout=5,
                       what="overflow in health")
    finally:
        rec.stop()
    t = read_trial(r["path"])
    end = t.metadata["trial_end"]
    drill = json.loads(end["streams"])["/drill/measured_cf"]
    assert int(end["overflow"]) > 0 and drill["overflow"] > 0
    assert drill["count"] + drill["overflow"] == n  # every sample is either in the file or counted
    assert drill["lost"] <= drill["overflow"]  # (sequence gaps inside the file)
    assert st["overflow"] > 0
    assert t.metadata["trial"]["calibration"] == "cal-abc123"
    assert t.attachments["calibration/cal-abc123.fsdcal"] == artifact.read_bytes()
