"""Run a real dmpc process with one fault injected, for the fail-fast tests:

    python tests/inject_fault.py plant-integrator-fails STEP -- plant six_rooms ...
    python tests/inject_fault.py zone-solver-raises STEP -- zone six_rooms --zone room3 ...

Everything is the real process (its bus, its solvers, its plant) except that, at MPC step STEP, the
plant's integrator or the zone's step raises the error those parts raise when they fail for real.
"""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    fault, step, separator, *args = argv
    assert separator == "--", "usage: inject_fault.py FAULT STEP -- DMPC ARGS"
    failing_step = int(step)
    if fault == "plant-integrator-fails":
        from dmpc.plant.simulator import BuildingSimulator

        real_step = BuildingSimulator.step
        calls = {"n": 0}

        def step_that_fails(self, *a, **k):
            calls["n"] += 1
            if calls["n"] > failing_step:
                raise RuntimeError('.../casadi/interfaces/sundials/cvodes_interface.cpp:360: CVode returned "CV_CONV_FAILURE"')
            return real_step(self, *a, **k)

        BuildingSimulator.step = step_that_fails
    elif fault == "zone-solver-raises":
        from dmpc.agents.process import ZoneAgent

        real_run_step = ZoneAgent.run_step

        def run_step_that_fails(self):
            if self.step_start is not None and self.step_start.step >= failing_step:
                raise FloatingPointError(f"{self.zone_id}: NaN in the NLP's constraint Jacobian (nlp_jac_g) at step {self.step_start.step}")
            return real_run_step(self)

        ZoneAgent.run_step = run_step_that_fails
    else:
        raise SystemExit(f"unknown fault {fault!r}")
    from dmpc.cli import main as dmpc_main

    return dmpc_main(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
