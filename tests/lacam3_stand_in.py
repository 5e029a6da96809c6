"""A stand-in for Kei18's lacam3 binary in the tests: the same command line (``-m MAP -i SCEN -N K -t SECONDS
-o RESULT``), our repair as its solver, and its result.txt written as lacam3 writes it."""

import argparse
import time

from app.core.instances import load_movingai
from app.core.lacam_result import lacam_result
from app.core.mapf.repair import repair
from app.experiments import independent_plans


def main() -> None:
    parser = argparse.ArgumentParser()
    for flag in ("-m", "-i", "-N", "-t", "-o", "-v", "-s"):
        parser.add_argument(flag)
    args = parser.parse_args()
    started = time.perf_counter()
    instance = load_movingai(args.m, args.i, int(args.N))
    outcome = repair(instance, independent_plans(instance), strategy="lacam", time_limit=float(args.t))
    elapsed_ms = (time.perf_counter() - started) * 1000
    with open(args.o, "w") as out:
        out.write(lacam_result(instance, outcome.plans, map_file=args.m, comp_time_ms=elapsed_ms))


if __name__ == "__main__":
    main()
