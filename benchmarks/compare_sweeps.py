"""Compare the trials of two sweep folders: identical V and G per trial, and the time each took.

    python benchmarks/compare_sweeps.py runs/paper-ray/seeds runs/paper-local/seeds

Used to check that two engines (``--engine ray`` / ``local``) or two versions of the code give
the same numbers: every trial present in both (``trials/<benchmark>/<method>/alpha=<a>/seed=<s>/
record.json``) is compared on its exact ``value`` and ``constraint``; the sums of the trial
seconds are printed beside. Exit status 1 when any trial differs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def records(folder: Path) -> dict[str, dict]:
    root = folder / "trials" if (folder / "trials").is_dir() else folder
    return {str(p.parent.relative_to(root)): json.loads(p.read_text()) for p in root.rglob("record.json")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", type=Path, help="a sweep folder (or its trials/ folder)")
    parser.add_argument("b", type=Path, help="the other sweep folder")
    args = parser.parse_args(argv)
    ra, rb = records(args.a), records(args.b)
    differ = []
    for key in sorted(set(ra) & set(rb)):
        x, y = ra[key], rb[key]
        if (x.get("value"), x.get("constraint")) != (y.get("value"), y.get("constraint")):
            differ.append(key)
            print(f"differs: {key}: V {x.get('value')} vs {y.get('value')}, G {x.get('constraint')} vs {y.get('constraint')}")
    common = len(set(ra) & set(rb))
    print(f"{common - len(differ)} identical, {len(differ)} differ; only in A: {len(set(ra) - set(rb))}, "
          f"only in B: {len(set(rb) - set(ra))}")
    print(f"sum of trial seconds: A {sum(r.get('seconds', 0) for r in ra.values()):.0f}, "
          f"B {sum(r.get('seconds', 0) for r in rb.values()):.0f}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
