"""The docstring examples of every module of ``safe_cce`` and ``envs`` run here, one test per module.

Each module is imported by name (found with :func:`pkgutil.walk_packages`), its examples are
collected with :class:`doctest.DocTestFinder` and run with the flags below, as
``doctest.testmod`` would; a failure shows doctest's report. A module without examples is
skipped, so the skips list the modules that still lack one.
"""
from __future__ import annotations

import doctest
import importlib
import io
import pkgutil
import tempfile

import pytest

import safe_cce_envs as envs
import safe_cce

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE

# modules not run, with the reason
SKIP = {
    # importing ``python -m`` entry points runs the command line (they end in ``raise SystemExit(main())``)
    "safe_cce.__main__": "a `python -m` entry point: importing it runs the command line",
    "safe_cce.sweep.__main__": "a `python -m` entry point: importing it runs the command line",
}
# modules whose examples are known to fail while they are rewritten (none at present)
XFAIL: dict[str, str] = {}


def _raise(name: str) -> None:
    raise ImportError(f"cannot import package {name} while listing the modules")


def _module_names() -> list[str]:
    names = []
    for package in (envs, safe_cce):
        names.append(package.__name__)
        names += [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".", onerror=_raise)]
    return sorted(names)


MODULES = _module_names()


def _param(name: str):
    marks = []
    if name in SKIP:
        marks.append(pytest.mark.skip(reason=SKIP[name]))
    if name in XFAIL:
        marks.append(pytest.mark.xfail(reason=XFAIL[name], strict=False))
    return pytest.param(name, marks=marks, id=name)


def test_the_module_list_covers_both_packages():
    # walk_packages recurses into subpackages: a broken listing would silently test nothing
    for name in ("safe_cce_envs.vehicle.env", "safe_cce_envs.vehicle.task", "safe_cce.pipelines.finite_cce", "safe_cce.cem.trainer",
                 "safe_cce.prediction.functional.emphatic", "safe_cce.sweep.engine"):
        assert name in MODULES, name
    assert set(SKIP) <= set(MODULES) and set(XFAIL) <= set(MODULES)


@pytest.mark.usefixtures("one_thread")  # see conftest.py
@pytest.mark.parametrize("name", [_param(n) for n in MODULES])
def test_docstring_examples(name, tmp_path, monkeypatch):
    module = importlib.import_module(name)
    tests = [t for t in doctest.DocTestFinder().find(module) if t.examples]
    if not tests:
        pytest.skip(f"{name} has no docstring examples")
    # examples that write files use tempfile.mkdtemp(): keep those inside pytest's tmp_path
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    report = io.StringIO()
    for test in tests:
        runner.run(test, out=report.write)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed:\n{report.getvalue()}"
