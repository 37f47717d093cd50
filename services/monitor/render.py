"""Text rendering of a monitor snapshot (pure functions: snapshot dict -> lines)."""

from __future__ import annotations

from typing import Any

BARS = "▁▂▃▄▅▆▇█"

_STATE_COLOR = {"ok": "32", "warn": "33", "degraded": "33", "limit": "31", "error": "31", "stale": "35",
                "silent": "35", "recording": "36", "down": "31", "overload": "31",
                "overloaded": "31"}


def sparkline(values: list[float], width: int = 60) -> str:
    vals = values[-width:]
    if not vals:
        return ""
    lo, hi = min(vals), max(vals)
    span = hi - lo
    if span <= 1e-12:
        return BARS[0] * len(vals)
    return "".join(BARS[min(len(BARS) - 1, int((v - lo) / span * (len(BARS) - 1) + 0.5))] for v in vals)


def _c(text: str, state: Any, color: bool) -> str:
    code = _STATE_COLOR.get(str(state))
    return f"\x1b[{code}m{text}\x1b[0m" if color and code else text


def _f(v: Any, fmt: str = "{:.2f}") -> str:
    return fmt.format(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def _vec(v: Any) -> str:
    if isinstance(v, list) and v:
        return "[" + " ".join(f"{x:+8.3f}" for x in v if isinstance(x, (int, float))) + "]"
    return "-"


def render(snap: dict[str, Any], *, endpoint: str = "", color: bool = True, width: int = 100) -> list[str]:
    """The dashboard as lines of text (each shorter than `width`)."""
    out: list[str] = []
    conn = "connected" if snap.get("connected") else "NO ROUTER (reconnecting)"
    out.append(f"fsd monitor  session {snap.get('session')}  {endpoint}  "
               + _c(conn, "ok" if snap.get("connected") else "down", color))
    out.append("")
    out.append(f"{'SERVICE':28} {'ALIVE':5} {'STATE':9} {'RATE Hz':>9} {'CPU%':>5} {'LAG99ms':>7} {'STALLS':>6}"
               "  LOSSES / LAST ERROR")
    for who, s in snap.get("services", {}).items():
        alive = "yes" if s.get("alive") else "no"
        losses = ", ".join(f"{k}={v}" for k, v in (s.get("losses") or {}).items() if v) or "-"
        err = s.get("last_error") or ""
        state = s.get("state", "?") if s.get("alive") else "down"
        load = s.get("load") if isinstance(s.get("load"), dict) else {}
        hot = "overload" if s.get("overloaded") else None
        figures = (f"{_f(load.get('cpu_pct'), '{:5.0f}'):>5} {_f(load.get('lag_p99_ms'), '{:7.0f}'):>7} "
                   f"{_f(load.get('stalls'), '{:6d}'):>6}")
        line = (f"{who[:28]:28} {alive:5} {_c(f'{state:9}', state, color)} {_f(s.get('rate_hz'), '{:9.1f}'):>9} "
                f"{_c(figures, hot, color)}  {losses}")
        if err:
            line += f"  ! {err[:40]}"
        out.append(line)
    if not snap.get("services"):
        out.append("(no service seen yet)")
    for warning in snap.get("overload") or []:
        out.append(_c(f"OVERLOAD {warning}"[: width - 1], "overload", color))
    out.append("")
    out.append(f"{'STREAM':26} {'RATE Hz':>9} {'AGE s':>7}  LATEST")
    for topic, st in snap.get("streams", {}).items():
        latest = st.get("latest") or {}
        if "force" in latest:
            shown = f"F {_vec(latest.get('force'))} N"
            if "torque" in latest:
                shown += f"  T {_vec(latest.get('torque'))} N·m"
        elif "position" in latest:
            shown = f"q {_vec(latest.get('position'))}"
        else:
            shown = "-"
        out.append(f"{topic[:26]:26} {st.get('rate_hz', 0):9.1f} {st.get('age_s', 0):7.2f}  {shown}"[: width * 2])
    if not snap.get("streams"):
        out.append("(no data stream yet)")
    out.append("")
    tip = snap.get("tip") or {}
    alarm = tip.get("alarm") or {}
    astate = alarm.get("state", "none")
    out.append(f"TIP |F| {_f(tip.get('magnitude'), '{:7.3f}')} N   alarm {_c(str(astate), astate, color)}"
               f" (warn {_f(alarm.get('warn_level'), '{:.1f}')} / limit {_f(alarm.get('limit_level'), '{:.1f}')} N)"
               f"   flags {','.join(tip.get('flags') or []) or '-'}")
    out.append("      " + sparkline(tip.get("sparkline") or [], min(60, width - 8)))
    cal = snap.get("calibration") or {}
    out.append(f"CALIBRATION {cal.get('id') or '-'}   compensator {cal.get('state') or '-'}")
    trial = snap.get("trial") or {}
    tstate = trial.get("state") or "-"
    elapsed = trial.get("elapsed_s")
    last = trial.get("last_status") or ""
    out.append(f"TRIAL {_c(str(tstate), tstate, color)}  {trial.get('trial') or ''} {trial.get('label') or ''}"
               f"  elapsed {_f(elapsed, '{:.1f}')} s" + (f"   last {_c(last, last, color)}" if last else ""))
    out.append("")
    out.append("q or Ctrl-C quits")
    return out
