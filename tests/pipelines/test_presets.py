"""One definition of "quick" (safe_cce.pipelines.presets), read by reproduce, the sweep and the scarce study."""
from __future__ import annotations

from safe_cce.pipelines.presets import QUICK_ARGS, QUICK_CONFIG


def test_reproduce_and_the_sweep_read_the_one_quick():
    from safe_cce.reproduce import RECIPES
    from safe_cce.sweep.paper import QUICK, paper_spec

    assert {r.name: r.quick for r in RECIPES} == {r.name: QUICK_ARGS[r.name] for r in RECIPES}
    assert QUICK is QUICK_CONFIG and paper_spec([0], quick=True).config == QUICK_CONFIG
    finite = QUICK_ARGS["chain_walk"]
    for field in ("iterations", "samples", "data_steps", "data_envs"):
        flag = "--" + field.replace("_", "-")
        assert finite[finite.index(flag) + 1] == str(QUICK_CONFIG[field])


def test_scarce_quick_is_the_preset_under_the_users_flags():
    from safe_cce.figures.scarce_cmdp import parse_args

    args = parse_args(["--quick", "--out", "x"])
    assert (args.seeds, args.trajectories, args.iterations, args.samples) == ([0, 1], [10, 100, 1000], 30, 100)
    assert parse_args(["--quick", "--iterations", "3"]).iterations == 3
