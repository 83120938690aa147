#!/usr/bin/env python3
"""PyElastica baseline: per-step cost of a cantilevered Cosserat rod.

This is the reference the Rust simulator (rodloop) is compared against. It
builds the same problem with PyElastica 1.0 -- a straight rod along +z from
the origin (L = 0.5 m, r = 0.02 m, rho = 2000 kg/m^3, E = 3e7 Pa, G = 1e7 Pa,
20 elements, no damping), base clamped with OneEndFixedBC, gravity
[0, -9.81, 0] as a forcing -- and integrates it with PositionVerlet at
dt = 1.6e-4 s (the largest stable step at 20 elements).

What is timed: only the stepping loop (`PositionVerlet.step` on the finalized
simulator), with time.perf_counter(), after an untimed warm-up run that pays
the numba JIT compilation. Each repeat rebuilds the simulator so every timed
run starts from the undeformed rod; best and median over --repeats are
reported. Output is a single JSON object on stdout; everything else goes to
stderr. Sanity check: the static tip deflection is qL^4/(8EI) ~ 0.051 m, so the
undamped tip y oscillates around about -0.05 m.
"""
import argparse
import contextlib
import json
import statistics
import sys
import time

try:
    import numpy as np
    import elastica as ea
    from elastica.timestepper.symplectic_steppers import PositionVerlet
except ImportError as exc:  # pragma: no cover
    print(f"pyelastica_baseline: cannot import elastica ({exc})", file=sys.stderr)
    sys.exit(3)


class Cantilever(ea.BaseSystemCollection, ea.Constraints, ea.Forcing):
    pass


def build(n_elements):
    """Return (finalized simulator, rod)."""
    sim = Cantilever()
    rod = ea.CosseratRod.straight_rod(
        n_elements,
        start=np.zeros(3),
        direction=np.array([0.0, 0.0, 1.0]),
        normal=np.array([0.0, 1.0, 0.0]),
        base_length=0.5,
        base_radius=0.02,
        density=2000.0,
        youngs_modulus=3e7,
        shear_modulus=1e7,
    )
    sim.append(rod)
    sim.constrain(rod).using(
        ea.OneEndFixedBC, constrained_position_idx=(0,), constrained_director_idx=(0,)
    )
    sim.add_forcing_to(rod).using(
        ea.GravityForces, acc_gravity=np.array([0.0, -9.81, 0.0])
    )
    sim.finalize()
    return sim, rod


def run(n_elements, dt, steps):
    """Build a fresh system, step it `steps` times; return (seconds, tip_y)."""
    sim, rod = build(n_elements)
    stepper = PositionVerlet()
    t = np.float64(0.0)
    dt = np.float64(dt)
    step = stepper.step
    start = time.perf_counter()
    for _ in range(steps):
        t = step(sim, t, dt)
    elapsed = time.perf_counter() - start
    return elapsed, float(rod.position_collection[1, -1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--elements", type=int, default=20)
    ap.add_argument("--dt", type=float, default=1.6e-4)
    args = ap.parse_args()
    steps = max(1, int(round(args.seconds / args.dt)))

    times, tip_y = [], float("nan")
    # Anything elastica prints goes to stderr; stdout is reserved for the JSON.
    with contextlib.redirect_stdout(sys.stderr):
        run(args.elements, args.dt, min(steps, 200))  # untimed JIT warm-up
        for _ in range(max(1, args.repeats)):
            elapsed, tip_y = run(args.elements, args.dt, steps)
            times.append(elapsed)

    best, median = min(times), statistics.median(times)
    version = getattr(ea, "__version__", None)
    if version is None:
        from elastica.version import VERSION as version
    print(json.dumps({
        "library": "pyelastica",
        "version": version,
        "elements": args.elements,
        "dt": args.dt,
        "seconds": args.seconds,
        "steps": steps,
        "us_per_step_best": best / steps * 1e6,
        "us_per_step_median": median / steps * 1e6,
        "ms_per_simulated_second_best": best / args.seconds * 1e3,
        "ms_per_simulated_second_median": median / args.seconds * 1e3,
        "tip_y": tip_y,
    }))


if __name__ == "__main__":
    main()
