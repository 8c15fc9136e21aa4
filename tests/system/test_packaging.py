"""How the project installs: every package listed, and the benchmarks under a name of their own.

The repository keeps the benchmarks in its ``envs/`` folder, but they install as
``safe_cce_envs`` (pyproject's ``package-dir``), so a user's own ``envs/`` folder or package does
not shadow them (issue 21: ``load_dataset("safe_cce:...")`` failed with ``module 'envs' has no
attribute 'BENCHMARKS'`` from such a folder).
"""
from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
INSTALLED_AS = {"safe_cce": "safe_cce", "envs": "safe_cce_envs", "recipes": "recipes"}


def test_pyproject_lists_every_package_of_the_tree():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert tool["package-dir"] == {"safe_cce_envs": "envs"}
    tree = sorted(".".join([INSTALLED_AS[folder], *init.parent.relative_to(ROOT / folder).parts])
                  for folder in INSTALLED_AS for init in (ROOT / folder).rglob("__init__.py"))
    assert sorted(tool["packages"]) == tree  # a new subpackage needs its line in pyproject.toml


def test_a_users_own_envs_folder_does_not_shadow_the_benchmarks(tmp_path):
    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "__init__.py").write_text("MINE = True\n")
    code = ("import envs, safe_cce_envs, safe_cce.data.torchrl_dataset as t\n"
            "assert envs.MINE and 'threshold_mdp' in safe_cce_envs.BENCHMARKS\n"
            "env = t.make_behaviour('uniform', safe_cce_envs.make('threshold_mdp'))\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
