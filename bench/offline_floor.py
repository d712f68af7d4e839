"""Where one step of the offline loop goes, and its floor: the Pinocchio calls alone.

    python bench/offline_floor.py [--duration 20] [--repeats 3]

Runs the offline loop (paper.yaml, the run_all measurement) and records the state of every step; then times, on
those states, only the Pinocchio calls one step makes: the camera kinematics (forwardKinematics with q̈ = 0,
updateFramePlacement, getFrameAcceleration, computeJointJacobians, getFrameJacobian), the controller's RNEA and
the plant's four ABA. That is the floor of a step while Pinocchio stays the robot model; the rest of the loop's
time per step is Python (the kernels' dispatch included). Loop and floor are measured alternately, ``repeats``
times, and the medians compared (the machine's speed drifts).

``sections``: one more run with each per-step part wrapped by a timer (inclusive times, each wrapper adds ~0.1 µs
per call), per step averaged over the run: what the table in docs/benchmarks.md calls the breakdown.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict

import numpy as np


def _loop(duration: float):
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import ClosedLoop

    return ClosedLoop(load_scenario('paper.yaml', [f'simulator.duration_s={duration}']))


def _pinocchio_per_step(robot, states) -> float:
    import pinocchio as pin

    m, d, fid, zero = robot.model, robot.data, robot.camera_fid, np.zeros(robot.nv)
    t0 = time.perf_counter()
    for q, dq, tau in states:
        pin.forwardKinematics(m, d, q, dq, zero)
        pin.updateFramePlacement(m, d, fid)
        pin.getFrameAcceleration(m, d, fid, pin.LOCAL)
        pin.computeJointJacobians(m, d)
        pin.getFrameJacobian(m, d, fid, pin.LOCAL)
        pin.rnea(m, d, q, dq, tau)
        for _ in range(4):
            pin.aba(m, d, q, dq, tau)
    return (time.perf_counter() - t0) / len(states)


def sections(duration: float = 20.0) -> dict[str, float]:
    """µs per step of each part of the loop (inclusive; indented names are inside the one above)."""
    import vslam_control.method.controller as controller_module

    loop = _loop(duration)
    acc: dict[str, float] = defaultdict(float)
    clock = time.perf_counter

    def wrap(obj, name, label, setter=setattr):
        f = getattr(obj, name)

        def timed(*a, **k):
            t0 = clock()
            r = f(*a, **k)
            acc[label] += clock() - t0
            return r
        setter(obj, name, timed)

    robot = loop.robot
    parts = ((robot, 'kinematics', 'camera kinematics'), (loop.twist_sensor, 'measure', 'twist sensor'),
             (loop.camera, 'measure', 'landmark sensor (every 10th step)'),
             (loop.fusion, 'correct_frames', 'observer correction (every 10th step)'),
             (loop.controller, 'step', 'controller step'), (loop.controller.trajectory, 'sample', '  reference'),
             (loop.controller.law, 'step', '  law'), (controller_module, 'damped_pinv_solve', '  damped least squares'),
             (robot, 'rnea', '  RNEA'), (loop.fusion, 'propagate', 'observer propagation'),
             (loop.sim, 'step', 'plant (RK4)'), (robot, 'aba', '  4 ABA'))
    for obj, name, label in parts:
        wrap(obj, name, label)
    res = loop.run()
    n = int(round(duration * 1000))
    out = {label: 1e6 * acc[label] / n for _, _, label in parts}
    top = sum(v for k, v in out.items() if not k.startswith(' '))
    out['loop: the rest (logging, bookkeeping)'] = 1e6 * res.wall_time_s / n - top
    out['total'] = 1e6 * res.wall_time_s / n
    return out


def measure(duration: float = 20.0, repeats: int = 3) -> dict:
    loop = _loop(duration)
    states = []
    step = loop.sim.step

    def recording(tau):
        states.append((loop.sim.q.copy(), loop.sim.dq.copy(), np.array(tau, dtype=float)))
        step(tau)
    loop.sim.step = recording
    loop.run()
    floors, steps = [], []
    for _ in range(repeats):
        floors.append(_pinocchio_per_step(loop.robot, states))
        steps.append(_loop(duration).run().wall_time_s / len(states))
    floor, per_step = statistics.median(floors), statistics.median(steps)
    return {'pinocchio_us_per_step': 1e6 * floor, 'loop_us_per_step': 1e6 * per_step,
            'python_us_per_step': 1e6 * (per_step - floor), 'floor_real_time_factor': 1e-3 / floor,
            'runs_pinocchio_us': [1e6 * f for f in floors], 'runs_loop_us': [1e6 * s for s in steps],
            'sections_us_per_step': sections(duration)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=20.0)
    ap.add_argument('--repeats', type=int, default=3)
    args = ap.parse_args()
    r = measure(args.duration, args.repeats)
    print(f"offline loop {r['loop_us_per_step']:.1f} µs per step: Pinocchio calls {r['pinocchio_us_per_step']:.1f} µs "
          f"(a loop of only them would run at {r['floor_real_time_factor']:.0f}× real time), Python "
          f"{r['python_us_per_step']:.1f} µs")
    for name, us in r['sections_us_per_step'].items():
        print(f'  {name:42s} {us:6.1f} µs')
    return 0


if __name__ == '__main__':
    sys.exit(main())
