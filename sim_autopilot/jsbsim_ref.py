"""JSBSim reference for the benchmark: how fast a mature 6-DOF flight model steps on this machine.

Loads the Cessna 172P (``c172p``) that the PyPI ``jsbsim`` wheel ships with its aircraft
data, starts it airborne in trimmed level cruise (1000 m above sea level, 90 kt calibrated,
heading north), and steps it at 100 Hz. ``jsbsim_steps_per_s`` times ``FGFDMExec.run()``
with ``time.perf_counter``; ``jsbsim_fly`` returns the state after a stretch of simulated
flight so a test can show the reference actually flies. JSBSim's console output is silenced
through its debug level (a process-wide setting of the JSBSim library only).

``jsbsim`` is the optional ``bench`` extra; it is imported when these functions are called.
"""

from __future__ import annotations

import math
import time
from typing import Any

DT_S = 0.01
"""Integration step of the reference, s (100 Hz, as the project's own model)."""
CRUISE_ALT_MSL_M = 1000.0
CRUISE_VC_KTS = 90.0
AIRCRAFT = "c172p"

_FT_M = 0.3048
_KT_MPS = 1852.0 / 3600.0


def _import_jsbsim() -> Any:
    try:
        import jsbsim
    except ImportError as exc:  # the optional "bench" extra is missing
        raise ImportError(
            "sim_autopilot.jsbsim_ref needs the 'jsbsim' package: pip install 'uav-swarm-companion[bench]'"
        ) from exc
    return jsbsim


def _trimmed_c172p() -> Any:
    """A c172p FGFDMExec in trimmed level cruise at dt = DT_S (it holds no files or sockets)."""
    jsbsim = _import_jsbsim()
    jsbsim.FGJSBBase().debug_lvl = 0  # silence banners and per-model messages
    fdm = jsbsim.FGFDMExec(None)  # None: the aircraft data shipped inside the wheel
    fdm.set_debug_level(0)
    if not fdm.load_model(AIRCRAFT):
        raise RuntimeError(f"JSBSim could not load aircraft {AIRCRAFT!r} from {fdm.get_root_dir()}")
    fdm.set_dt(DT_S)
    fdm["ic/h-sl-ft"] = CRUISE_ALT_MSL_M / _FT_M
    fdm["ic/vc-kts"] = CRUISE_VC_KTS
    fdm["ic/gamma-deg"] = 0.0
    fdm["ic/psi-true-deg"] = 0.0
    if not fdm.run_ic():
        raise RuntimeError("JSBSim rejected the c172p initial conditions (run_ic failed)")
    fdm["propulsion/set-running"] = -1  # all engines running
    fdm["fcs/mixture-cmd-norm"] = 1.0
    try:
        fdm["simulation/do_simple_trim"] = 1  # full longitudinal trim
    except Exception as exc:  # jsbsim.TrimFailureError; its type varies by version
        raise RuntimeError(
            f"JSBSim could not trim the c172p at {CRUISE_ALT_MSL_M} m, {CRUISE_VC_KTS} kt: {exc}"
        ) from exc
    return fdm


def _state(fdm: Any) -> dict[str, float]:
    return {
        "sim_time_s": float(fdm["simulation/sim-time-sec"]),
        "alt_msl_m": float(fdm["position/h-sl-ft"]) * _FT_M,
        "alt_agl_m": float(fdm["position/h-agl-ft"]) * _FT_M,
        "airspeed_cal_mps": float(fdm["velocities/vc-kts"]) * _KT_MPS,
        "airspeed_true_mps": float(fdm["velocities/vt-fps"]) * _FT_M,
        "climb_rate_mps": -float(fdm["velocities/v-down-fps"]) * _FT_M,
        "bank_rad": math.radians(float(fdm["attitude/phi-deg"])),
        "pitch_rad": math.radians(float(fdm["attitude/theta-deg"])),
        "throttle": float(fdm["fcs/throttle-cmd-norm"]),
        "engine_rpm": float(fdm["propulsion/engine/engine-rpm"]),
    }


def jsbsim_fly(seconds: float) -> dict[str, float]:
    """Fly the trimmed c172p for ``seconds`` of simulated time, hands off; return its state.

    Keys (units in the names): sim_time_s, alt_msl_m, alt_agl_m, airspeed_cal_mps,
    airspeed_true_mps, climb_rate_mps, bank_rad, pitch_rad, throttle (0..1), engine_rpm.
    ``sim_time_s`` counts from the end of the trim.
    """
    if not (math.isfinite(seconds) and seconds >= 0.0):
        raise ValueError(
            f"seconds (simulated flight time) must be finite and >= 0, got {seconds!r}"
        )
    fdm = _trimmed_c172p()
    t0_s = float(fdm["simulation/sim-time-sec"])
    for _ in range(round(seconds / DT_S)):
        if not fdm.run():
            raise RuntimeError("JSBSim stopped the c172p run early (run() returned False)")
    state = _state(fdm)
    state["sim_time_s"] -= t0_s
    return state


def jsbsim_steps_per_s(n_steps: int = 20000) -> float:
    """JSBSim c172p steps per wall-clock second at dt 0.01 s, timed over ``n_steps`` run() calls."""
    if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    run = _trimmed_c172p().run
    t0 = time.perf_counter()
    for _ in range(int(n_steps)):
        run()
    elapsed_s = time.perf_counter() - t0
    return n_steps / elapsed_s
