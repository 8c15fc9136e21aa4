"""The data-efficiency study as sweeps: its trials are the ones its hand-rolled loop ran (same configs)."""
from __future__ import annotations

from safe_cce.figures import data_efficiency as de
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.sweep import expand


def _old_config(benchmark, size, seed, method, args) -> FiniteCCEConfig:
    """The config the study's own loop built before it became a sweep (written out, not derived)."""
    steps = {"chain_walk": 10, "random_mdp": 20}[benchmark]
    env = {"chain_walk": {"alpha": [8.0]}, "random_mdp": {"alpha": [-0.5], "initial_state": 0}}[benchmark]
    evaluator = "etd-lstd" if method == "cce-etd-lstd" else "tabular"
    return FiniteCCEConfig(
        benchmark=benchmark, env_kwargs=dict(env), seed=seed, iterations=args.iterations, samples=args.samples,
        evaluator=evaluator, data_envs=max(1, size // steps), data_steps=steps,
        confidence=None if evaluator == "etd-lstd" else args.confidence, infeasible_rank="violation",
        weighting="rank", smoothing=1.0, std_smoothing=0.2, bootstrap=0)


def test_the_sweeps_run_the_studys_trials_with_its_configs():
    args = de.parser().parse_args(["--sizes", "100", "400", "20000", "--seeds", "0", "3", "--iterations", "4",
                                   "--samples", "20", "--etd-max-transitions", "400"])
    got = {}
    for spec in de.sweep_specs(args).values():
        for t in expand(spec):
            got[(t.benchmark, t.config["data_envs"], t.seed, t.method)] = t.config
    want = {}
    for b in args.benchmarks:
        for n in args.sizes:
            for s in args.seeds:
                for m in args.methods:
                    if m == "cce-etd-lstd" and n > args.etd_max_transitions:
                        continue
                    want[(b, de.data_envs(b, n), s, m)] = _old_config(b, n, s, m, args).to_dict()
    assert got.keys() == want.keys()  # ETD only up to --etd-max-transitions
    for key, config in want.items():
        assert got[key] == config, key
