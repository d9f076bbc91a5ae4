"""Measure MetaDrive's map from normalized actions to vehicle motion (the ActionMap's numbers).

``python -m hmarl_cbf.envs.metadrive.identify [--json FILE]`` drives MetaDrive 0.4.3's
``static_default`` vehicle (the MARL envs' model) on a long straight road: for a grid of
speeds it teleports the car to the speed, applies one throttle / brake command for one env
step (0.1 s) and records the realised acceleration; then it holds a steering command with
the speed kept fixed and records the steady yaw rate. It prints the fitted gains next to
:class:`~hmarl_cbf.envs.metadrive.action_map.ActionMap`'s and the largest relative errors.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from .action_map import ActionMap
from .assets import require_assets

SPEEDS = (2.0, 5.0, 10.0, 15.0, 20.0)
THROTTLES = (-0.3, -0.2, -0.1, 0.25, 0.5, 0.75, 1.0)
STEERINGS = (0.02, 0.05, 0.1)  # small commands: the kinematic regime at every speed measured


def _env():
    from metadrive.envs.metadrive_env import MetaDriveEnv

    env = MetaDriveEnv(dict(use_render=False, log_level=50, map="SSSS", traffic_density=0, num_scenarios=1,
                            start_seed=0, out_of_road_done=False, crash_vehicle_done=False,
                            on_continuous_line_done=False, horizon=None,
                            vehicle_config=dict(vehicle_model="static_default")))
    env.reset()
    return env


def _place(vehicle, speed: float) -> None:
    vehicle.set_position((20.0, 7.0))
    vehicle.set_heading_theta(0.0)
    vehicle.set_roll(0)
    vehicle.set_pitch(0)
    vehicle.set_velocity([1.0, 0.0], speed)
    vehicle.set_angular_velocity(0.0)


def _forward_speed(vehicle) -> float:
    th = vehicle.heading_theta
    return float(vehicle.velocity[0] * math.cos(th) + vehicle.velocity[1] * math.sin(th))


def measure() -> dict:
    """Realised accelerations ``[speed, throttle]`` [m/s²] and yaw rates ``[speed, steering]`` [rad/s]."""
    require_assets()
    env = _env()
    try:
        v = env.agent
        accel = np.zeros((len(SPEEDS), len(THROTTLES)))
        for i, s in enumerate(SPEEDS):
            for j, thr in enumerate(THROTTLES):
                _place(v, s)
                for _ in range(2):  # settle the suspension, speed held
                    env.step([0.0, 0.0])
                    v.set_velocity([1.0, 0.0], s)
                env.step([0.0, thr])
                accel[i, j] = (_forward_speed(v) - s) / 0.1
        yaw = np.zeros((len(SPEEDS), len(STEERINGS)))
        for i, s in enumerate(SPEEDS):
            for j, st in enumerate(STEERINGS):
                _place(v, s)
                rates = []
                for k in range(8):
                    h0 = v.heading_theta
                    env.step([st, 0.01])
                    d = v.velocity / max(float(np.hypot(*v.velocity)), 1e-6)
                    v.set_velocity(d, s)  # hold the speed
                    if k >= 4:
                        rates.append(((v.heading_theta - h0 + math.pi) % (2 * math.pi) - math.pi) / 0.1)
                yaw[i, j] = float(np.mean(rates))
        return {"speeds": list(SPEEDS), "throttles": list(THROTTLES), "steerings": list(STEERINGS),
                "acceleration": accel.tolist(), "yaw_rate": yaw.tolist()}
    finally:
        env.close()


def compare(m: dict, am: ActionMap | None = None) -> dict:
    """Fitted gains and the ActionMap's prediction errors for measurements ``m``."""
    am = am or ActionMap()
    thr, acc = np.array(m["throttles"]), np.array(m["acceleration"])
    pos, neg = thr > 0, thr < 0
    accel_gain = float((acc[:, pos] / thr[pos]).mean())
    brake_gain = float((acc[:, neg] / thr[neg]).mean())
    v, st, yaw = np.array(m["speeds"])[:, None], np.array(m["steerings"])[None], np.array(m["yaw_rate"])
    l_eff = v * st * am.max_steer / yaw  # r = v δ / L_eff with δ = steering · max_steer
    kinematic = (v * np.abs(yaw)) <= am.max_lateral_accel  # the regime the safety layer plans in
    vv = np.broadcast_to(v, yaw.shape)
    slope, intercept = np.polyfit(vv[kinematic], l_eff[kinematic], 1)
    # what the ActionMap predicts for the same commands
    a_pred = np.where(thr > 0, thr * am.accel_gain, thr * am.brake_gain)[None]
    yaw_pred = v * st * am.max_steer / (am.wheelbase + am.understeer * v)
    return {"accel_gain": accel_gain, "brake_gain": brake_gain, "wheelbase": float(intercept),
            "understeer": float(slope),
            "max_rel_error_acceleration": float(np.abs(acc - a_pred).max() / np.abs(acc).max()),
            "max_rel_error_yaw_rate": float((np.abs(yaw - yaw_pred) / np.abs(yaw))[kinematic].max()),
            "action_map": vars(am)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", help="write the measurements and the fit to this file")
    args = p.parse_args(argv)
    m = measure()
    fit = compare(m)
    print("acceleration [m/s²] (rows: speed m/s, columns: throttle)")
    print("        " + " ".join(f"{t:>7.2f}" for t in m["throttles"]))
    for s, row in zip(m["speeds"], m["acceleration"], strict=True):
        print(f"{s:>6.1f}  " + " ".join(f"{a:>7.3f}" for a in row))
    print("yaw rate [rad/s] (rows: speed m/s, columns: steering)")
    for s, row in zip(m["speeds"], m["yaw_rate"], strict=True):
        print(f"{s:>6.1f}  " + " ".join(f"{r:>7.4f}" for r in row))
    am = fit["action_map"]
    for key in ("accel_gain", "brake_gain", "wheelbase", "understeer"):
        print(f"{key:<12} measured {fit[key]:>8.4f}   ActionMap {am[key]:>8.4f}")
    print(f"largest relative error of the map: acceleration {fit['max_rel_error_acceleration']:.3f}, "
          f"yaw rate {fit['max_rel_error_yaw_rate']:.3f} (lateral acceleration ≤ {am['max_lateral_accel']} m/s²)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"measurements": m, "fit": fit}, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
