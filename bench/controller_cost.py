"""Controller step cost and where it goes: Pinocchio calls against the Python around them.

    python bench/controller_cost.py [--steps 2000]

Times ``TaskSpaceController.step`` on the states of an offline paper.yaml run (square being drawn), then the
Pinocchio calls one step makes (camera kinematics, RNEA) on the same states. The difference is Python, the compiled
kernels (law, damped least squares, computed torque, reference) and their dispatch. (Away from singularities the
damped least squares makes no LAPACK call: its one-inverse fast path is a kernel.)
"""

from __future__ import annotations

import argparse
import sys
import time


def measure(steps: int = 2000) -> dict:
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import ClosedLoop

    scn = load_scenario('paper.yaml', ['simulator.duration_s=9.0'])
    loop = ClosedLoop(scn)
    log = loop.run().log
    robot, ctl = loop.robot, loop.controller
    # States of the square being drawn: continue the run for `steps` steps, then time each part on them.
    sim, dt = loop.sim, scn.control_dt
    t0_s = float(log.t[-1]) + dt
    states = []
    for k in range(steps):
        kin = robot.kinematics(sim.q, sim.dq)
        states.append((t0_s + k * dt, sim.q.copy(), sim.dq.copy(), kin.R.copy(), kin.p.copy()))
        out = ctl.step(t0_s + k * dt, sim.q, sim.dq, kin.R, kin.p, dt, kin)
        sim.step(out.tau)
    t_total = time.perf_counter()
    for t, q, dq, r, p in states:
        kin = robot.kinematics(q, dq)
        ctl.step(t, q, dq, r, p, dt, kin)
    total = (time.perf_counter() - t_total) / steps
    t_kin = time.perf_counter()
    for _, q, dq, _, _ in states:
        robot.kinematics(q, dq)
    kin_cost = (time.perf_counter() - t_kin) / steps
    t_pin = time.perf_counter()
    for _, q, dq, _, _ in states:
        robot.rnea(q, dq, dq)
        robot.kinematics(q, dq)
    pin_cost = (time.perf_counter() - t_pin) / steps
    return {'controller_step_us': 1e6 * (total - kin_cost), 'kinematics_us': 1e6 * kin_cost,
            'pinocchio_calls_us': 1e6 * (pin_cost - kin_cost) + 1e6 * kin_cost,
            'python_overhead_us': 1e6 * (total - pin_cost)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--steps', type=int, default=2000)
    args = ap.parse_args()
    r = measure(args.steps)
    print(f"controller step (kinematics passed in): {r['controller_step_us']:.1f} µs; camera kinematics "
          f"{r['kinematics_us']:.1f} µs")
    print(f"of kinematics + step: Pinocchio calls {r['pinocchio_calls_us']:.1f} µs, Python and the kernels "
          f"{r['python_overhead_us']:.1f} µs")
    return 0


if __name__ == '__main__':
    sys.exit(main())
