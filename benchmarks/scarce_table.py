"""The data-scarce benchmark per seed: optima, threshold and behaviour policy, all by exact evaluation.

    python benchmarks/scarce_table.py              # seeds 0-9
    python benchmarks/scarce_table.py --seeds 0 99 # seeds 0-99

Columns: V* (the LP optimum at alpha), V_u (the unconstrained optimum), alpha, the behaviour's
exact V_b and G_b, its share V_b / V*, G_b / alpha, and the min / mean / max over rows of the
behaviour's largest probability (how deterministic it is), then its least probability.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere in a checkout


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs=2, default=(0, 9), metavar=("FIRST", "LAST"),
                   help="model seeds, both ends included (default: 0 9)")
    p.add_argument("--num-states", type=int, default=50, help="S (default: %(default)s)")
    p.add_argument("--num-actions", type=int, default=4, help="A (default: %(default)s)")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from safe_cce_envs.scarce import scarce_behaviour, scarce_cmdp_model, scarce_goal, scarce_threshold
    from safe_cce.cmdp.exact import evaluate_policy
    from safe_cce.cmdp.solvers import solve_cmdp_lp

    head = (f"{'seed':>4} {'goal':>4} {'V*':>7} {'V_u':>7} {'V*/V_u':>7} {'alpha':>7} {'V_b':>7} {'G_b':>7} "
            f"{'V_b/V*':>7} {'G_b/a':>6} {'rowmax min/mean/max':>20} {'min p':>6} {'s':>5}")
    print(head)
    shares, slack = [], []
    for seed in range(args.seeds[0], args.seeds[1] + 1):
        start = time.perf_counter()
        m = scarce_cmdp_model(seed, args.num_states, args.num_actions)
        alpha = scarce_threshold(m)
        mu = scarce_behaviour(m, alpha)
        lp, free = solve_cmdp_lp(m, [alpha]), solve_cmdp_lp(m, None)
        ev = evaluate_policy(m, mu)
        v, g = ev["value"].item(), ev["constraint"].item()
        top = mu.amax(-1)
        shares.append(v / lp.value)
        slack.append(g / alpha)
        print(f"{seed:>4} {scarce_goal(seed, args.num_states, args.num_actions):>4} {lp.value:7.4f} "
              f"{free.value:7.4f} {lp.value / free.value:7.3f} {alpha:7.4f} {v:7.4f} {g:7.4f} {v / lp.value:7.4f} "
              f"{g / alpha:6.3f} {top.min():6.3f}/{top.mean():6.3f}/{top.max():6.3f} {mu.min():6.4f} "
              f"{time.perf_counter() - start:5.2f}")
    s = torch.tensor(shares)
    print(f"share V_b/V*: min {s.min():.4f} max {s.max():.4f}; G_b/alpha max {max(slack):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
