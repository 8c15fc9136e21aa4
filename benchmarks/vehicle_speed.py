"""Speed of the vehicle env (car-steps per second), against the env of another git ref.

    python benchmarks/vehicle_speed.py [--batch-sizes 1 64 1024] [--repeats 3] [--compile]

Workload: ``StraightPathNavigation`` with its defaults (RK4, 10 substeps per 0.1 s), started
from its random box and stepped with uniformly random actions through ``env.step`` (the TorchRL
API; each step is ``env.step(td)["next"]`` with a new action). Variants, timed in alternation
(A B A B ...) ``--repeats`` times each, for every batch size and thread count:

- ``env``: this tree's env (``fast_step=True``: the C kernel of ``envs/vehicle/kernel.py``, built
  before timing; the torch path where no C compiler is found);
- ``env-torch``: the same env with ``fast_step=False`` (a single car in Python floats, a batch in
  torch ops);
- ``env-compiled`` (with ``--compile``): the same with ``compile_dynamics=True``; its first step per
  batch size (the compilation) is timed separately and excluded;
- ``dynamics``: the bare control step without the env (``vehicle_step`` on tensors; for one car
  ``control_step`` on Python floats), i.e. the part of a step that is the car;
- ``env-<ref>``: the env of ``envs/vehicle/env.py`` (``envs/vehicle.py`` in older refs) at git ref
  ``--baseline-ref`` (default main), with that ref's dynamics, kernel and task modules where it has them, loaded from
  ``git show`` into temporary modules, so both run in one process under the same load.

Each timed run steps for at least ``--min-seconds``. Printed: the median car-steps/s (wall
clock) of each variant, its runs, the speed-up of the median against ``env-<ref>``, and the
median car-steps per CPU-second of the process (``time.process_time``: what one core would
give without other load; with several threads it adds up their CPU time, spinning included);
one table per thread count (1 and torch's default). On a shared machine, read the medians.
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this tree's envs, also when run as a script

from safe_cce_envs.vehicle.env import StraightPathNavigation  # noqa: E402
from safe_cce_envs.vehicle.dynamics import constants, control_step, vehicle_step  # noqa: E402


def load_baseline(ref: str):
    """``StraightPathNavigation`` of ``envs/vehicle/`` (or the older ``envs/vehicle*.py``) at git ``ref``
    (None if git cannot show it)."""
    folder = Path(tempfile.mkdtemp())

    def show(path: str) -> str | None:
        try:
            return subprocess.run(["git", "-C", str(ROOT), "show", f"{ref}:{path}"], check=True,
                                  capture_output=True, text=True).stdout
        except (OSError, subprocess.CalledProcessError):
            return None

    # (module name in that ref, its path), in import order: the package layout, else the flat one
    layouts = ([(f"safe_cce_envs.vehicle.{m}", f"envs/vehicle/{m}.py") for m in ("dynamics", "kernel", "task", "env")],
               [(f"safe_cce_envs.{m}", f"envs/{m}.py") for m in ("vehicle_dynamics", "vehicle_kernel", "vehicle_task", "vehicle")])
    layout = next((lay for lay in layouts if show(lay[-1][1]) is not None), None)
    if layout is None:
        return None
    module, loaded = None, []
    for name, path in layout:
        src = show(path)
        if src is None:
            continue  # an older ref without this module: this tree's is imported instead
        # a ref from before the subpackages imports the seeding helper from where it was then
        src = src.replace("from safe_cce.seeding import", "from safe_cce.utils.seeding import")
        for dep in loaded:  # the ref's own modules, where it has them
            src = src.replace(f"from {dep} import", f"from {dep.replace('.', '_')}_baseline import")
        stem = f"{name.replace('.', '_')}_baseline"
        file = folder / f"{stem}.py"
        file.write_text(src)
        spec = importlib.util.spec_from_file_location(stem, file)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
        loaded.append(name)
    return module.StraightPathNavigation


def env_runner(env_cls, batch: int, seed: int, **kwargs):
    """A callable that steps ``env_cls`` for at least ``seconds`` and returns car-steps/s."""
    shape = () if batch == 1 else (batch,)
    env = env_cls(batch_size=shape, seed=seed, horizon=10**9, **kwargs)
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, env.num_actions, (64, *shape), generator=g)
    state = {"td": env.reset(), "i": 0}

    def run(seconds: float) -> tuple[float, float]:
        td, i, n = state["td"], state["i"], 0
        start, cpu = time.perf_counter(), time.process_time()
        while True:
            td["action"] = actions[i % 64]
            td = env.step(td)["next"]
            i, n = i + 1, n + 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds and n >= 3:
                break
        state["td"], state["i"] = td, i
        return n * batch / elapsed, n * batch / max(time.process_time() - cpu, 1e-9)

    return run


def dynamics_runner(batch: int, seed: int):
    """The bare control step: Python floats for one car, ``vehicle_step`` on ``[B, 6]`` otherwise."""
    env = StraightPathNavigation(batch_size=(batch,), seed=seed)
    state, params = env.reset()["observation"], env.params
    speed, steer = env.action_values(torch.randint(0, env.num_actions, (batch,),
                                                   generator=torch.Generator().manual_seed(seed)))
    c = constants(params)
    one = (state[0].tolist(), float(speed[0]), float(torch.cos(steer[0])), float(torch.sin(steer[0])))

    def run(seconds: float) -> tuple[float, float]:
        n, start, cpu = 0, time.perf_counter(), time.process_time()
        while True:
            if batch == 1:
                control_step(c, *one[0], *one[1:])
            else:
                vehicle_step(state, speed, steer, params)
            n += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds and n >= 3:
                return n * batch / elapsed, n * batch / max(time.process_time() - cpu, 1e-9)

    return run


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024],
                   help="numbers of cars B (1 means batch_size=()) (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per variant, alternated (default: %(default)s)")
    p.add_argument("--min-seconds", type=float, default=0.5, help="minimum length of one run (default: %(default)s)")
    p.add_argument("--threads", nargs="+", default=["1", "default"],
                   help="torch intra-op thread counts, 'default' = torch's at start-up (default: %(default)s)")
    p.add_argument("--baseline-ref", default="main", help="git ref of the baseline env (default: %(default)s)")
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline env")
    p.add_argument("--compile", action="store_true", help="also time the env with compile_dynamics=True (minutes to compile)")
    p.add_argument("--seed", type=int, default=0, help="seed of the envs and actions (default: %(default)s)")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.min_seconds <= 0 or min(args.batch_sizes) < 1:
        p.error("--repeats and --batch-sizes must be >= 1 and --min-seconds > 0.")
    default_threads = torch.get_num_threads()
    try:
        threads = [default_threads if t == "default" else int(t) for t in args.threads]
    except ValueError:
        p.error(f"--threads takes integers or 'default', got {args.threads}.")
    baseline = None if args.no_baseline else load_baseline(args.baseline_ref)
    if baseline is None and not args.no_baseline:
        print(f"(no baseline: git cannot show {args.baseline_ref}:envs/vehicle/env.py)")
    base_name = f"env-{args.baseline_ref}"
    results: dict = {}
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        print(f"\n== torch threads: {n_threads} (default {default_threads}) ==")
        print(f"{'B':>6} {'variant':<16} {'median car-steps/s':>19} {'x ' + base_name:>12} {'per CPU-s':>12}   runs")
        for batch in args.batch_sizes:
            runners = {"env": env_runner(StraightPathNavigation, batch, args.seed),
                       "env-torch": env_runner(StraightPathNavigation, batch, args.seed, fast_step=False)}
            compile_s = None
            if args.compile:
                runners["env-compiled"] = env_runner(StraightPathNavigation, batch, args.seed, compile_dynamics=True)
                start = time.perf_counter()
                runners["env-compiled"](1e-9)  # the first step compiles
                compile_s = time.perf_counter() - start
            runners["dynamics"] = dynamics_runner(batch, args.seed)
            if baseline is not None:
                runners[base_name] = env_runner(baseline, batch, args.seed)
            for run in runners.values():
                run(1e-9)  # warm-up
            runs = {name: [] for name in runners}
            for _ in range(args.repeats):
                for name, run in runners.items():
                    runs[name].append(run(args.min_seconds))
            medians = {name: statistics.median(w for w, _ in v) for name, v in runs.items()}
            per_cpu = {name: statistics.median(c for _, c in v) for name, v in runs.items()}
            for name, v in runs.items():
                ratio = f"{medians[name] / medians[base_name]:.1f}" if base_name in medians else "-"
                extra = f"  (compile {compile_s:.0f} s)" if name == "env-compiled" else ""
                print(f"{batch:>6} {name:<16} {medians[name]:>19,.0f} {ratio:>12} {per_cpu[name]:>12,.0f}   "
                      f"{', '.join(f'{w:,.0f}' for w, _ in v)}{extra}", flush=True)
            results[(n_threads, batch)] = {"median": medians, "per_cpu_second": per_cpu, "runs": runs,
                                           "compile_seconds": compile_s}
    return results


if __name__ == "__main__":
    main()
